"""The stall recovery above the policy (onboard.robot.stall)."""

import math

import numpy as np
import pytest

from onboard.robot.stall import StallKick, StallRule

G = np.array([1.0, 0.0])


def _angle(v: np.ndarray) -> float:
    return math.degrees(math.atan2(v[1], v[0]))


def test_no_kick_while_the_face_changes():
    k = StallKick(StallRule(1.0, 0.5, 45.0))
    for t in range(100):
        assert np.array_equal(k.direction(t % 3, G), G)
    assert k.kicks == 0 and not k.kicking


def test_a_stall_turns_the_direction_for_the_kick_then_the_other_way():
    k = StallKick(StallRule(1.0, 0.5, 45.0))  # 10 ticks still, then 5 ticks turned
    out = [_angle(k.direction(7, G)) for _ in range(40)]
    # ticks 0..9 count the stall (tick 0 is the face's first), tick 10 starts the first kick
    assert out[:10] == [0.0] * 10
    assert out[10:15] == pytest.approx([-45.0] * 5)  # clockwise first
    # the count restarted when the kick began: the next kick starts 10 ticks after the first
    assert out[15:20] == [0.0] * 5
    assert out[20:25] == pytest.approx([45.0] * 5)  # the other way
    assert out[25:30] == [0.0] * 5 and out[30:35] == pytest.approx([-45.0] * 5)
    assert k.kicks == 3


def test_a_face_change_restarts_the_count_but_not_a_running_kick():
    k = StallKick(StallRule(1.0, 0.5, 90.0))
    for _ in range(11):
        k.direction(2, G)  # the 11th tick starts the kick
    assert k.kicking and k.kicks == 1
    v = k.direction(5, G)  # new face: the kick runs on
    assert _angle(v) == pytest.approx(-90.0)
    for _ in range(3):
        k.direction(5, G)
    assert not k.kicking
    assert np.array_equal(k.direction(5, G), G)


def test_reset_forgets_the_face_the_count_and_the_kicks():
    k = StallKick(StallRule(0.5, 0.5, 30.0))
    for _ in range(20):
        k.direction(1, G)
    assert k.kicks > 0
    k.reset()
    assert k.kicks == 0 and not k.kicking
    assert np.array_equal(k.direction(1, G), G)


def test_the_turn_keeps_the_length_of_the_direction():
    k = StallKick(StallRule(0.1, 1.0, 60.0))
    g = np.array([0.6, 0.8])
    k.direction(0, g)
    v = k.direction(0, g)
    assert np.linalg.norm(v) == pytest.approx(1.0)
    assert _angle(v) - _angle(g) == pytest.approx(-60.0)


def test_rule_round_trip_parse_and_errors():
    r = StallRule(3.0, 1.5, 45.0)
    assert StallRule.from_dict(r.as_dict()) == r
    assert StallRule.parse("3,1.5,45") == r
    assert StallRule.from_dict(None) is None
    for bad, match in [
        ({"after_s": 3, "kick_s": 1}, "exactly the keys"),
        ({"after_s": 3, "kick_s": 1, "angle_deg": 45, "x": 1}, "exactly the keys"),
        ({"after_s": "3", "kick_s": 1, "angle_deg": 45}, "must be a number"),
        ({"after_s": True, "kick_s": 1, "angle_deg": 45}, "must be a number"),
        ({"after_s": 0, "kick_s": 1, "angle_deg": 45}, "after_s 0.0 is outside"),
        ({"after_s": 3, "kick_s": 11, "angle_deg": 45}, "kick_s 11.0 is outside"),
        ({"after_s": 3, "kick_s": 1, "angle_deg": 200}, "angle_deg 200.0 is outside"),
        ({"after_s": float("nan"), "kick_s": 1, "angle_deg": 45}, "finite"),
        ([3, 1, 45], "must be a table"),
    ]:
        with pytest.raises(ValueError, match=match):
            StallRule.from_dict(bad)  # type: ignore[arg-type]
    for text in ("3,1.5", "3,x,45", ""):
        with pytest.raises(ValueError, match="stall kick"):
            StallRule.parse(text)
