"""The simulator C-step (toolchain.gps.sim_cstep): improvements measured in the simulator itself
from each start's restored state, so the improved sequence realises what the C-step reports."""

import dataclasses
import json

import numpy as np
import pytest

from tests import shipped
from toolchain.gps.cstep import CStepConfig
from toolchain.gps.sim_cstep import kl_weights
from toolchain.gps.train import GpsConfig
from toolchain.realise import main


def test_the_weights_keep_the_kl_step_and_ignore_diverged_runs():
    rng = np.random.default_rng(0)
    cost = rng.uniform(0.5, 0.9, 16)
    for kl in (0.1, 0.5, 1.5):
        w = kl_weights(cost, kl)
        assert w.sum() == pytest.approx(1.0)
        assert np.sum(w * np.log(16 * w + 1e-300)) == pytest.approx(kl, abs=1e-6)
        assert w[np.argmin(cost)] == w.max()  # the cheapest weighs most
    cost[3] = np.inf
    w = kl_weights(cost, 0.5)
    assert w[3] == 0.0 and w.sum() == pytest.approx(1.0)
    assert np.all(kl_weights(np.full(4, np.inf), 0.5) == 0.0)
    assert kl_weights(np.full(4, 0.7), 0.5) == pytest.approx(np.full(4, 0.25))
    # more than log n is not reachable: all weight on the cheapest
    w = kl_weights(np.array([0.3, 0.4, 0.5]), 10.0)
    assert w[0] == pytest.approx(1.0, abs=1e-6)


def test_the_method_is_checked():
    with pytest.raises(ValueError, match="cstep.method"):
        CStepConfig(method="mppi")
    with pytest.raises(ValueError, match="true state"):
        GpsConfig(rollout_sensing="onboard", cstep=CStepConfig(method="sim"))


def test_the_simulator_c_step_realises_what_it_reports(tmp_path):
    """Against the fitted models' C-step on the same start points: the simulator C-step's
    improved sequences, run again from the restored states by toolchain.realise, cost what the
    C-step measured (Flat: a restore is exact), and no start point gets worse than its replay."""
    rc = main(
        [
            "--config", "configs/ablation/fast-blend.toml",
            "--policy", str(shipped.policy()),
            "--rollouts", "2", "--steps", "25", "--points", "3", "--workers", "1",
            "--t-sub", "5", "--cstep-method", "sim", "lqg", "--s-step", "--s-step-points", "4",
            "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert rc == 0
    sim, lqg = json.loads((tmp_path / "results.json").read_text())["variants"]
    assert (sim["method"], lqg["method"]) == ("sim", "lqg")
    assert sim["recorded"] == lqg["recorded"]  # the same start points
    # its "prediction" is the simulator's: the recorded actions' cost is the replay's
    assert sim["predicted_sampling"]["mean"] == pytest.approx(sim["realised"]["replay"]["mean"])
    # the improved sequence, run again, costs what the C-step found
    assert sim["realised"]["improved"]["mean"] == pytest.approx(
        sim["predicted_improved"]["mean"], abs=1e-9
    )
    assert sim["predicted_improved"]["mean"] <= sim["predicted_sampling"]["mean"]
    assert sim["minus_policy"]["improved"]["mean"] <= sim["minus_policy"]["replay"]["mean"] + 1e-12
    stats = sim["c_step_stats"]
    cfg = CStepConfig()
    per_point = 1 + cfg.sim_iterations * (cfg.sim_samples + 1)
    # one simulator C-step on the S-step's 4 starts and the 3 chosen ones (shared ones once)
    assert sim["s_step_points"] == lqg["s_step_points"] == 4
    m = stats["sim_runs"] / per_point
    assert m == int(m) and 4 <= m <= 7 and stats["sim_steps"] == stats["sim_runs"] * 5
    assert stats["simulated_s"] == pytest.approx(0.1 * stats["sim_steps"])
    assert np.isfinite(sim["realised"]["fitted"]["mean"])  # the S-step's network ran


def test_a_training_iteration_runs_with_the_simulator_c_step():
    from sim.worldspec import WorldSpec
    from toolchain.gps.train import iteration

    cfg = GpsConfig(
        rollouts=2, steps=12, epochs=1, max_points=4,
        cstep=dataclasses.replace(CStepConfig(), method="sim", t_sub=4, sim_samples=3,
                                  sim_iterations=1),
    )  # fmt: skip
    net, m = iteration(WorldSpec(), None, 0, cfg, workers=1)
    assert m["points"] == 4 and m["sim_runs"] == 4 * (1 + 1 * (3 + 1))
    assert m["predicted_cost_new"] <= m["predicted_cost_sampling"]
    assert np.isfinite(m["s_step_loss"]) and net is not None
