import numpy as np
import pytest

from onboard.constants import REST_MAX_B, REST_MIN_B
from onboard.robot import ACT_DIM, LAYOUT_VERSION, OBS_DIM, build_observation, select
from onboard.robot.layout import (
    EXTRA_SLICES,
    OBS_DIMS,
    OBS_SLICES,
    action_to_rest_lengths,
    extra_inputs,
    layout_of,
    support_tilt,
)
from onboard.robot.remap import reduce_bar_pseudovectors, reduce_cables
from onboard.robot.topology import DELTA
from tests.onboard.states import B, random_state


def test_dimensions():
    assert LAYOUT_VERSION == 1
    assert OBS_DIM == 45 and ACT_DIM == 24
    assert OBS_DIMS == {1: 45, 2: 47, 3: 57}
    assert [layout_of(n) for n in (45, 47, 57)] == [1, 2, 3]
    for version, dim in OBS_DIMS.items():
        covered = np.zeros(dim, dtype=int)
        for sl in (*OBS_SLICES.values(), *EXTRA_SLICES.get(version, {}).values()):
            covered[sl] += 1
        assert np.all(covered == 1)
    with pytest.raises(ValueError, match="no observation layout"):
        layout_of(46)


def test_support_tilt_is_the_bottom_faces_upward_normal_in_the_vehicle_frame():
    from onboard.tracking import estimated_nodes

    rng = np.random.default_rng(4)
    for face in (0, 7, 13):
        q = estimated_nodes(face, B)  # neutral, ``face`` flat on the ground
        d = rng.normal(size=2)
        assert support_tilt(select(q, d), q) == pytest.approx(np.zeros(2), abs=1e-9)
        theta = 0.3  # tipped about the world y axis: the normal leans toward +x
        rot = np.array(
            [[np.cos(theta), 0, np.sin(theta)], [0, 1, 0], [-np.sin(theta), 0, np.cos(theta)]]
        )
        qt = (q - q.mean(axis=0)) @ rot.T
        h = select(qt, d)
        assert h.face == face
        t = support_tilt(h, qt)
        assert np.hypot(*t) == pytest.approx(np.sin(theta))
        # back in the world frame (A is a rotation about z, reflected or not)
        assert (h.A.T @ np.array([t[0], t[1], 0.0]))[:2] == pytest.approx([np.sin(theta), 0.0])


def test_layout_2_appends_the_tilt_to_the_layout_1_observation():
    rng = np.random.default_rng(5)
    s = random_state(rng, 0.2)
    d = rng.normal(size=2)
    h = select(s.node_pos_m, d)
    y1 = build_observation(h, s.rest_length_m, s.bar_omega_rad_s, d, B)
    tilt = support_tilt(h, s.node_pos_m)
    y2 = build_observation(
        h,
        s.rest_length_m,
        s.bar_omega_rad_s,
        d,
        B,
        extra_inputs(2, h, s.node_pos_m, s.node_vel_m_s),
    )
    assert y2.shape == (47,) and np.array_equal(y2[:45], y1)
    assert np.allclose(y2[EXTRA_SLICES[2]["support_tilt"]], tilt)
    assert extra_inputs(1, h, s.node_pos_m, s.node_vel_m_s) is None
    with pytest.raises(ValueError, match="layout 4"):
        extra_inputs(4, h, s.node_pos_m, s.node_vel_m_s)


def test_observation_content():
    rng = np.random.default_rng(0)
    for _ in range(50):
        s = random_state(rng, 0.2)
        d = rng.normal(size=2)
        h = select(s.node_pos_m, d)
        y = build_observation(h, s.rest_length_m, s.bar_omega_rad_s, d, B)
        assert y.dtype == np.float32 and y.shape == (OBS_DIM,)
        assert y[0] == (1.0 if h.face_type == DELTA else 0.0)
        assert np.allclose(y[OBS_SLICES["rest_length_b"]], reduce_cables(s.rest_length_m, h) / B)
        w = reduce_bar_pseudovectors(s.bar_omega_rad_s, h).ravel()
        assert np.allclose(y[OBS_SLICES["bar_omega_rad_s"]], w, atol=1e-6)
        c, sn = y[OBS_SLICES["waypoint_dir"]]
        assert np.isclose(np.arctan2(sn, c), h.track(d), atol=1e-6)


def test_action_is_clipped_to_bounds():
    rng = np.random.default_rng(1)
    s = random_state(rng, 0.1)
    h = select(s.node_pos_m, np.array([1.0, 0.0]))
    u = rng.uniform(-1, 2, size=24)
    out = action_to_rest_lengths(u, h, B)
    assert np.all(out >= REST_MIN_B * B - 1e-12) and np.all(out <= REST_MAX_B * B + 1e-12)
