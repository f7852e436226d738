"""The traversability oracle (toolchain.planner): receding-horizon planning on the simulator
itself around a base controller, its trial world never restored."""

import json

import numpy as np
import pytest

from tests import shipped
from toolchain.cli import main
from toolchain.planner import PlannerConfig


def _eval(tmp_path, name, *more):
    out = tmp_path / name
    rc = main(
        [
            "eval", "--bundle", str(shipped.bundle("gps-sync-flat-normal")), "--trials", "2",
            "--seconds", "5", "--workers", "1", "--no-progress", "--out", str(out), *more,
        ]
    )  # fmt: skip
    assert rc == 0
    return json.loads((out / "results.json").read_text())


def test_the_planner_moves_faster_toward_the_waypoint_than_its_base(tmp_path):
    """Eq. 15 rewards the CoM's velocity toward the waypoint: planned on the simulator, the
    same bundle moves faster along it on the same trials, and the planning world predicts the
    cost the trial then gets (Flat: a close model)."""
    base = _eval(tmp_path, "base")
    plan = _eval(tmp_path, "plan", "--planner", "8", "--planner-horizon", "5")
    assert plan["controller"].startswith("planner 1x8 h5/1 around ")
    fwd = [sum(t["forward_cm_s"] for t in d["per_trial"]) for d in (base, plan)]
    assert fwd[1] > fwd[0] + 1.0
    for t in plan["per_trial"]:
        s = t["controller_stats"]
        assert s["replans"] == 50 and s["runs"] == 50 * PlannerConfig(samples=8).runs_per_replan
        assert s["steps"] == 5 * s["runs"] and s["diverged"] == 0
        assert s["realised_cost"] == pytest.approx(s["predicted_cost"], rel=0.02)
    assert "controller_stats" not in base["per_trial"][0]  # only the planner reports them


def test_replanning_every_few_steps_plans_less_often(tmp_path):
    d = _eval(tmp_path, "r", "--planner", "2", "--planner-horizon", "4", "--planner-replan", "2")
    s = d["per_trial"][0]["controller_stats"]
    assert s["replans"] == 25 and s["runs"] == 25 * 3 and np.isfinite(s["predicted_cost"])


def test_the_budget_is_checked(tmp_path, capsys):
    with pytest.raises(ValueError, match="replan"):
        PlannerConfig(horizon=3, replan=4)
    with pytest.raises(ValueError, match="samples"):
        PlannerConfig(samples=0)
    assert PlannerConfig(samples=8, iterations=2).runs_per_replan == 1 + 16 + 2
    rc = main(
        [
            "eval", "--bundle", str(shipped.bundle("gps-sync-flat-normal")), "--trials", "1",
            "--seconds", "1", "--planner", "2", "--onboard-sensing", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert rc == 2 and "--planner runs on the simulator's state" in capsys.readouterr().err
