"""The service's belief as a scene (issue 45, telemetry: "the estimate onboard"): the neutral
shape resting on the debounced bottom face, cables coloured by their measured rest lengths."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.constants import BAR_LENGTH_M
from onboard.mcap_export import resting_on
from onboard.robot.topology import neutral_nodes, topology
from tests.foxglove_decode import entities as _entities


@pytest.mark.parametrize("face", range(20))
def test_the_shape_rests_on_its_face_and_keeps_its_size(face):
    q = resting_on(face)
    on_ground = topology().faces[face]
    assert np.abs(q[on_ground, 2]).max() < 1e-9
    others = np.setdiff1d(np.arange(12), on_ground)
    assert q[others, 2].min() > 0.05  # every other node above the ground
    d0 = np.linalg.norm(neutral_nodes(BAR_LENGTH_M)[:, None] - neutral_nodes(BAR_LENGTH_M), axis=2)
    assert np.linalg.norm(q[:, None] - q, axis=2) == pytest.approx(d0, abs=1e-9)  # a rigid turn


def test_no_scene_before_a_bottom_face_and_grey_for_a_silent_module():
    pytest.importorskip("foxglove")
    from onboard.mcap_export import ESTIMATE_FRAME_ID, estimate_update

    assert estimate_update({"t": 0.0, "mu": None}, 0.0) is None
    assert estimate_update({"t": 0.0, "mu": 20}, 0.0) is None
    ent = _entities(estimate_update({"mu": 3, "measured_m": [1.0] * 23 + [None]}, 1.0))
    assert {e.frame_id for e in ent.values()} == {ESTIMATE_FRAME_ID}
    colours = ent["cables"].lines[0].colors
    assert len(colours) == 48 and colours[-1].r == pytest.approx(0.6) == colours[-1].b
    assert colours[0].b != pytest.approx(0.6)
    # a value that is no number (a damaged record) is no reading, not an error
    ent = _entities(estimate_update({"mu": 3, "measured_m": ["x"] + [1.0] * 23}, 1.0))
    assert ent["cables"].lines[0].colors[0].g == pytest.approx(0.6)
    # without a reading at all, every cable grey, and the face still drawn
    ent = _entities(estimate_update({"mu": 3}, 1.0))
    assert all(c.g == pytest.approx(0.6) for c in ent["cables"].lines[0].colors)
    assert len(ent["bottom_face"].triangles[0].points) == 3
