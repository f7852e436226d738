"""The frame rule (onboard.robot.selection): Eq. 10 by default, a Delta track offset, hysteresis."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings

from onboard.robot.remap import candidates, select, select_among
from onboard.robot.selection import SelectionRule, Selector
from onboard.robot.topology import DELTA, LAMBDA, topology
from onboard.tracking import estimated_nodes
from tests.onboard.states import B, states_and_directions


def _face(kind: int) -> int:
    return int(np.flatnonzero(topology().face_type == kind)[0])


def _world(opt, track_rad: float) -> np.ndarray:
    """The world direction whose reduced track in frame ``opt`` is ``track_rad``."""
    v = np.array([math.cos(track_rad), math.sin(track_rad), 0.0])
    return (opt.A.T @ v)[:2]


@settings(max_examples=60, deadline=None)
@given(states_and_directions())
def test_the_default_rule_is_eq10(sample):
    s, d, _ = sample
    opts = candidates(s.node_pos_m)
    assert Selector().choose(opts, d).j == select_among(opts, d).j == select(s.node_pos_m, d).j


@settings(max_examples=60, deadline=None)
@given(states_and_directions())
def test_lambda_frames_are_mirror_images_so_an_offset_cannot_change_them(sample):
    # why the offset applies to Delta faces only: the two Lambda frames' tracks of any direction
    # add up to 180 degrees, so "the frame nearest theta" splits them at +-90 whatever theta is
    s, d, _ = sample
    opts = candidates(s.node_pos_m)
    if opts[0].face_type != LAMBDA:
        return
    t = [o.track(d) for o in opts]
    assert abs(math.remainder(t[0] + t[1] - math.pi, 2 * math.pi)) < 1e-9


def test_delta_offset_picks_the_frame_whose_track_is_nearest_the_offset():
    opts = candidates(estimated_nodes(_face(DELTA), B), _face(DELTA))
    assert len(opts) == 3
    g = _world(opts[0], math.radians(50.0))  # tracks: +50 in frame 0, the others +-120 from it
    assert np.allclose(sorted(math.degrees(o.track(g)) for o in opts), [-70, 50, 170], atol=1e-6)
    assert Selector().choose(opts, g) is opts[0]  # Eq. 10: |50| < |-70|
    steered = Selector(SelectionRule(math.radians(-26.0))).choose(opts, g)
    assert math.degrees(steered.track(g)) == pytest.approx(-70.0)  # |-70 + 26| < |50 + 26|


def test_hysteresis_keeps_the_frame_on_the_same_face_within_the_margin():
    face = _face(DELTA)
    opts = candidates(estimated_nodes(face, B), face)
    sel = Selector(SelectionRule(0.0, math.radians(30.0)))
    first = sel.choose(opts, _world(opts[0], math.radians(55.0)))
    assert first is opts[0]
    # the goal moves to +65 in frame 0 (-55 in a neighbour): 10 degrees worse, kept
    assert sel.choose(opts, _world(opts[0], math.radians(65.0))) is opts[0]
    # at +80 frame 0 is 40 degrees worse than the best (-40): switched
    g = _world(opts[0], math.radians(80.0))
    assert sel.choose(opts, g) is select_among(opts, g) is not opts[0]
    # without hysteresis, or after reset, the same goal at +65 gives Eq. 10's answer
    g = _world(opts[0], math.radians(65.0))
    assert Selector().choose(opts, g) is not opts[0]
    sel.choose(opts, _world(opts[0], math.radians(55.0)))
    sel.reset()
    assert sel.choose(opts, g) is select_among(opts, g)


def test_hysteresis_does_not_carry_over_to_another_face():
    sel = Selector(SelectionRule(0.0, math.radians(90.0)))
    a, b = _face(DELTA), int(np.flatnonzero(topology().face_type == DELTA)[1])
    oa = candidates(estimated_nodes(a, B), a)
    ob = candidates(estimated_nodes(b, B), b)
    sel.choose(oa, np.array([1.0, 0.0]))
    g = np.array([0.3, -1.0])
    assert sel.choose(ob, g) is select_among(ob, g)


def test_rule_from_dict_round_trip_and_errors():
    r = SelectionRule.from_dict({"delta_track_deg": -26, "hysteresis_deg": 30.0})
    assert r.as_dict() == {"delta_track_deg": -26.0, "hysteresis_deg": 30.0}
    assert SelectionRule.from_dict(r.as_dict()) == r
    assert SelectionRule.from_dict(None).is_eq10 and SelectionRule.from_dict({}).is_eq10
    for bad, msg in [
        ({"delta_track_deg": 61}, "outside"),
        ({"hysteresis_deg": -1}, "outside"),
        ({"delta_track_deg": float("nan")}, "finite"),
        ({"delta_track_deg": "-26"}, "must be a number"),
        ({"hysteresis_deg": True}, "must be a number"),
        ({"offset": 3}, "unknown keys"),
        ([1, 2], "table/object"),
    ]:
        with pytest.raises(ValueError, match=msg):
            SelectionRule.from_dict(bad)  # type: ignore[arg-type]
