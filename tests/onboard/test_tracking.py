import numpy as np
import pytest

from onboard.robot import bottom_face
from onboard.robot.topology import topology
from onboard.tracking import (
    Debouncer,
    HeadingTracker,
    _rotation_between,
    estimated_nodes,
    face_frames,
)


def test_debouncer_needs_k_identical_answers():
    d = Debouncer(3)
    assert [d.update(f) for f in [4, 4, 5, 4, 4, 4, 7, 7, 7]] == [
        None,
        None,
        None,
        None,
        None,
        4,
        4,
        4,
        7,
    ]
    with pytest.raises(ValueError):
        Debouncer(0)


def test_estimated_frames_put_each_face_at_the_bottom():
    for f in range(20):
        assert bottom_face(estimated_nodes(f, 1.94)) == f


def test_heading_is_kept_world_fixed_over_rigid_edge_rolls():
    """Roll the rigid neutral shape across a chain of edges; the tracker's goal must stay the
    same world direction as the true one."""
    topo = topology()
    normals, frames = face_frames()
    rng = np.random.default_rng(0)
    face = 2
    world_from_body = frames[face]  # the first face's estimated world frame is the true one
    g_world = np.array([np.cos(0.4), np.sin(0.4), 0.0])
    tr = HeadingTracker(face, 0.4)
    for _ in range(30):
        nxt = int(topo.face_neighbors[face, rng.integers(3)])
        # rigid roll about the shared edge until the next face's normal points down
        r = _rotation_between(world_from_body @ normals[nxt], np.array([0.0, 0.0, -1.0]))
        world_from_body = r @ world_from_body
        tr.on_face(nxt)
        face = nxt
        true_in_body = world_from_body.T @ g_world
        assert np.allclose(tr.goal_body, true_in_body, atol=1e-9)
        # and in the new face's estimated frame it points where the true direction does, up to that
        # frame's yaw: compare angles relative to the face's own heading
        est = frames[face] @ tr.goal_body
        assert np.isclose(est[2], 0.0, atol=1e-9)
    assert tr.crossings == 30
