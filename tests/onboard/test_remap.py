"""Property tests of the selection function and the remapping H = A L (issue 2, Sec. 4)."""

import numpy as np
from hypothesis import HealthCheck, given, settings

from onboard.robot import RobotState, build_observation, centre_of_mass, select, symmetry_group
from onboard.robot.layout import action_to_rest_lengths, rest_lengths_to_action
from onboard.robot.orientation import bottom_face, rot_z
from onboard.robot.remap import (
    candidates,
    neighbor_face,
    neighbor_tri,
    reduce_state,
    restore_state,
    same_tri,
)
from onboard.robot.topology import DELTA, topology
from tests.onboard.states import B, random_state, states_and_directions

PROPERTY = settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def relabel(s: RobotState, k: int) -> RobotState:
    g = symmetry_group()
    return RobotState(
        node_pos_m=s.node_pos_m[g.node_perm[k]],
        node_vel_m_s=s.node_vel_m_s[g.node_perm[k]],
        bar_omega_rad_s=s.bar_omega_rad_s[g.bar_perm[k]],
        rest_length_m=s.rest_length_m[g.cable_perm[k]],
    )


def transform(s: RobotState, m: np.ndarray, shift: np.ndarray) -> RobotState:
    """Apply an orthogonal map ``m`` (about the origin) and a translation to the whole state."""
    return RobotState(
        node_pos_m=s.node_pos_m @ m.T + shift,
        node_vel_m_s=s.node_vel_m_s @ m.T,
        bar_omega_rad_s=np.linalg.det(m) * (s.bar_omega_rad_s @ m.T),
        rest_length_m=s.rest_length_m,
    )


def canonical(s: RobotState, direction: np.ndarray) -> np.ndarray:
    """Everything the reduced space holds: face type, reduced state, reduced direction, obs."""
    h = select(s.node_pos_m, direction)
    r = reduce_state(s, h)
    y = build_observation(h, s.rest_length_m, s.bar_omega_rad_s, direction, B)
    d = h.reduce_direction(direction)
    return np.concatenate([[h.face_type], r.as_vector(), d / np.linalg.norm(d), y])


def vertical_mirror(angle: float) -> np.ndarray:
    n = np.array([np.cos(angle), np.sin(angle), 0.0])
    return np.eye(3) - 2.0 * np.outer(n, n)


@PROPERTY
@given(states_and_directions())
def test_canonical_form(sample):
    s, direction, rng = sample
    ref = canonical(s, direction)
    k = int(rng.integers(24))
    assert np.allclose(canonical(relabel(s, k), direction), ref, atol=1e-9), f"relabel {k}"
    rz = rot_z(rng.uniform(-np.pi, np.pi))
    assert np.allclose(
        canonical(transform(s, rz, np.zeros(3)), rz[:2, :2] @ direction), ref, atol=1e-9
    ), "rotation about the vertical"
    shift = np.array([*rng.uniform(-100, 100, 2), 0.0])
    assert np.allclose(canonical(transform(s, np.eye(3), shift), direction), ref, atol=1e-9)
    mirror = vertical_mirror(rng.uniform(-np.pi, np.pi))
    assert np.allclose(
        canonical(transform(s, mirror, np.zeros(3)), mirror[:2, :2] @ direction), ref, atol=1e-9
    ), "mirror in a vertical plane"


@PROPERTY
@given(states_and_directions(max_amplitude_b=0.3))
def test_round_trip_and_track_bounds(sample):
    s, direction, _ = sample
    h = select(s.node_pos_m, direction)
    back = restore_state(reduce_state(s, h), h, centre_of_mass(s.node_pos_m))
    assert np.allclose(back.as_vector(), s.as_vector(), atol=1e-9)
    nu = np.degrees(abs(h.track(direction)))
    assert nu <= (60.0 if h.face_type == DELTA else 90.0) + 1e-9
    # actions: physical -> reduced -> physical is the identity inside the bounds
    assert np.allclose(
        action_to_rest_lengths(rest_lengths_to_action(s.rest_length_m, h, B), h, B), s.rest_length_m
    )
    # the reduced frame puts the bottom triangle onto the reference face, handedness fixed
    reduced = reduce_state(s, h)
    assert bottom_face(reduced.node_pos_m) == topology().faces.tolist().index(
        topology().faces[_ref(h.face_type)].tolist()
    )
    assert np.isclose(abs(np.linalg.det(h.A)), 1.0)


def _ref(face_type: int) -> int:
    from onboard.robot.topology import reference_face

    return reference_face(face_type)


def test_all_24_relabelings_give_the_same_reduced_state():
    rng = np.random.default_rng(7)
    for _ in range(40):
        s = random_state(rng, 0.2)
        d = rng.normal(size=2)
        ref = canonical(s, d)
        for k in range(24):
            assert np.allclose(canonical(relabel(s, k), d), ref, atol=1e-9)


def test_candidate_counts_and_duplication_sets():
    rng = np.random.default_rng(3)
    t = topology()
    seen = set()
    for _ in range(300):
        s = random_state(rng, 0.15)
        d = rng.normal(size=2)
        h = select(s.node_pos_m, d)
        opts = candidates(s.node_pos_m)
        assert len(opts) == (3 if h.face_type == DELTA else 2)
        assert len({o.j for o in opts}) == len(opts)
        if h.face_type == DELTA:  # three Delta candidates are 120 degrees apart
            hd = sorted(np.mod([o.heading_rad for o in opts], 2 * np.pi))
            assert np.allclose(np.diff(hd), 2 * np.pi / 3)
            assert len({o.reflect for o in opts}) == 1
        else:  # one proper and one improper candidate
            assert {o.reflect for o in opts} == {True, False}
        st = same_tri(s.node_pos_m, h)
        assert len(st) == len(opts) - 1 and all(o.j != h.j for o in st)
        nb = neighbor_tri(s.node_pos_m, h)
        mu2 = neighbor_face(s.node_pos_m, h.face)
        assert mu2 in t.face_neighbors[h.face] and all(o.face == mu2 for o in nb)
        seen.add(h.face_type)
    assert seen == {0, 1}


def test_bottom_face_on_a_known_pose():
    """Rest the neutral shape on Delta face 5 (normal straight down): it is the bottom face."""
    from onboard.robot import neutral_nodes

    t = topology()
    q = neutral_nodes(B)
    for f in range(20):
        a, b, c = q[t.faces[f]]
        n = np.cross(b - a, c - b)
        n /= np.linalg.norm(n)
        # rotation taking n to -z
        v = np.cross(n, [0, 0, -1.0])
        cth = float(n @ [0, 0, -1.0])
        vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        r = np.eye(3) + vx + vx @ vx / (1 + cth)
        assert bottom_face(q @ r.T) == f
