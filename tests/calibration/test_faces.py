"""Step 6's arithmetic: the rolling order of the faces, the per-module mounting fit and the
retrained rows (``calibration.faces``), on the shipped classifier's own rows."""

from pathlib import Path

import numpy as np
import pytest

from calibration import faces as fc
from onboard.bundle_writer import knn_rows
from onboard.robot.topology import face_adjacency_matrix
from sim.physics.sensors import mount_errors

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "quickstep-flat-normal"


@pytest.fixture(scope="module")
def rows():
    x, y, k = knn_rows((SHIPPED / "classifier.onnx").read_bytes())
    return x, y


def test_faces_are_visited_by_rolling_over_one_edge_at_a_time():
    order = fc.face_order(20)
    assert sorted(order) == list(range(20))
    adj = face_adjacency_matrix()
    assert all(adj[a, b] for a, b in zip(order, order[1:], strict=False))
    assert fc.face_order(5) == order[:5]


def _recorded(x, y, faces, rot, rng, n=30, noise=0.01):
    out = {}
    for f in faces:
        pick = x[y == f][rng.choice(np.sum(y == f), n, replace=False)]
        turned = fc.rotate_rows(pick, rot) + rng.normal(scale=noise, size=pick.shape)
        out[f] = turned.astype(np.float32)
    return out


def test_mounting_is_recovered_from_a_few_faces(rows):
    x, y = rows
    rng = np.random.default_rng(3)
    truth = np.transpose(mount_errors(rng, 180.0, 3.0), (0, 2, 1))  # actual = R designed
    rec = _recorded(x, y, fc.face_order(6), truth, rng)
    fit = fc.fit_mounts(x, y, rec)
    cos = (np.einsum("mij,mij->m", fit.rotation, truth) - 1) / 2
    err_deg = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert err_deg.max() < 1.5, err_deg
    assert fit.problems() == []
    new_x, new_y = fc.retrained_rows(x, y, rec, fit)
    assert new_x.shape == (len(x) + 6 * 30, 72) and new_x.dtype == np.float32
    assert np.allclose(np.linalg.norm(new_x.reshape(-1, 24, 3), axis=-1), 1, atol=1e-5)
    assert list(new_y[len(x) :: 30]) == sorted(rec)


def test_a_recording_on_the_wrong_face_is_named(rows):
    x, y = rows
    rng = np.random.default_rng(4)
    truth = np.transpose(mount_errors(rng, 180.0, 3.0), (0, 2, 1))
    order = fc.face_order(8)
    rec = _recorded(x, y, order, truth, rng)
    rec[order[5]] = rec.pop(order[6])  # the robot was on the next face when face 5 was recorded
    fit = fc.fit_mounts(x, y, rec)
    assert fit.bad_faces() == [order[5]]  # only the wrong one is blamed
    problems = fit.problems()
    assert len(problems) == 1 and problems[0].startswith(f"face {order[5]}: the readings do not")


def test_a_dead_accelerometer_is_named(rows):
    x, y = rows
    rng = np.random.default_rng(5)
    rec = _recorded(x, y, fc.face_order(6), np.broadcast_to(np.eye(3), (24, 3, 3)), rng)
    for f in rec:  # module 11 reads noise only
        rec[f] = rec[f].copy()
        v = rng.normal(size=(len(rec[f]), 3))
        rec[f][:, 33:36] = v / np.linalg.norm(v, axis=1, keepdims=True)
    problems = fc.fit_mounts(x, y, rec).problems()
    assert any(p.startswith("module 11: its accelerometer") for p in problems), problems
