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
            "--seconds", "4", "--workers", "1", "--no-progress", "--out", str(out), *more,
        ]
    )  # fmt: skip
    assert rc == 0
    return json.loads((out / "results.json").read_text())


def test_the_planner_moves_faster_toward_the_waypoint_than_its_base(tmp_path):
    """Eq. 15 rewards the CoM's velocity toward the waypoint: planned on the simulator, the
    same bundle moves faster along it on the same trials, and the planning world predicts the
    cost the trial then gets (Flat: a close model)."""
    base = _eval(tmp_path, "base")
    plan = _eval(tmp_path, "plan", "--planner", "4", "--planner-horizon", "4")
    assert plan["controller"].startswith("planner 1x4 h4/1 around ")
    fwd = [sum(t["forward_cm_s"] for t in d["per_trial"]) for d in (base, plan)]
    assert fwd[1] > fwd[0] + 1.0
    for t in plan["per_trial"]:
        s = t["controller_stats"]
        assert s["replans"] == 40 and s["runs"] == 40 * PlannerConfig(samples=4).runs_per_replan
        assert s["steps"] == 4 * s["runs"] and s["diverged"] == 0
        assert s["realised_cost"] == pytest.approx(s["predicted_cost"], rel=0.02)
    assert "controller_stats" not in base["per_trial"][0]  # only the planner reports them


def test_replanning_every_few_steps_plans_less_often(tmp_path):
    d = _eval(tmp_path, "r", "--planner", "2", "--planner-horizon", "4", "--planner-replan", "2")
    s = d["per_trial"][0]["controller_stats"]
    assert s["replans"] == 20 and s["runs"] == 20 * 3 and np.isfinite(s["predicted_cost"])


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


def test_the_planners_rollouts_label_a_fitted_network(tmp_path):
    """toolchain.research.distil: the planner's noise-free rollouts around a policy record the
    actions it commanded (not the policy's own), and the policy fitted to them is written."""
    import onnxruntime as ort

    from toolchain.research.distil import main as distil

    rc = distil(
        [
            "--config", "configs/ablation/fast-blend.toml", "--policy", str(shipped.policy()),
            "--rollouts", "2", "--steps", "8", "--planner", "3", "--planner-horizon", "3",
            "--epochs", "30", "--blend", "1.0", "--workers", "1", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert rc == 0
    d = json.loads((tmp_path / "results.json").read_text())
    assert 2 * 8 <= d["pairs"] <= 3 * 2 * 8  # every step, and up to two SameTri copies
    assert d["planner"]["samples"] == 3 and len(d["planner_distance_m"]) == 2
    assert d["labels"] == 16 and d["mean_residual_b"] > 1e-4  # the planner's, not the policy's
    fitted = tmp_path / d["variants"][0]["file"]
    y = np.zeros((1, 45), dtype=np.float32)
    y[0, 0] = 1.0

    def run(path):
        s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return s.run(None, {s.get_inputs()[0].name: y})[0]

    assert not np.allclose(run(fitted), run(shipped.policy()))  # it learned from the labels
    with np.load(tmp_path / "pairs.npz") as z:
        assert z["y"].shape == (d["pairs"], 45) and z["u"].shape == (d["pairs"], 24)


def test_dagger_rounds_plan_around_the_last_network_and_replay_earlier_pairs(tmp_path, capsys):
    """``distil --rounds 2``: round 2 plans around round 1's fitted network on the next seeds,
    fits on its own pairs and round 1's, and a second call keeps both rounds (resume)."""
    from toolchain.research.distil import main as distil

    argv = [
        "--config", "configs/ablation/fast-blend.toml", "--policy", str(shipped.policy()),
        "--rollouts", "1", "--steps", "6", "--planner", "2", "--planner-horizon", "2",
        "--epochs", "3", "--blend", "1.0", "--workers", "1", "--rounds", "2",
        "--out", str(tmp_path),
    ]  # fmt: skip
    assert distil(argv) == 0
    r1, r2 = (json.loads((tmp_path / f"round-{k}" / "results.json").read_text()) for k in (1, 2))
    assert r1["replay"] == [] and r1["fit_pairs"] == r1["pairs"] and r1["seed"] == 40_000_000
    assert r2["seed"] == 40_000_001 and r2["policy"] == str(
        tmp_path / "round-1" / "fitted-e3-b1.onnx"
    )
    assert r2["replay"] == [str(tmp_path / "round-1")]
    assert r2["fit_pairs"] == r2["pairs"] + r1["pairs"]
    capsys.readouterr()
    assert distil(argv) == 0  # both done: nothing run again
    assert capsys.readouterr().out.count("done (its network plans the next round)") == 2
    with pytest.raises(SystemExit):
        distil([*argv, "--epochs", "3", "5"])
    # --rollouts 0: a fit of the rounds' pairs alone, no planning
    rounds = [str(tmp_path / f"round-{k}") for k in (1, 2)]
    fit = [*argv[:-6], "--rollouts", "0", "--replay", *rounds, "--out", str(tmp_path / "fit")]
    assert distil(fit) == 0
    f = json.loads((tmp_path / "fit" / "results.json").read_text())
    assert f["pairs"] == f["labels"] == 0 and f["fit_pairs"] == r1["pairs"] + r2["pairs"]
    with pytest.raises(SystemExit):
        distil([*fit[:-4], "--out", str(tmp_path / "no")])  # nothing to fit
