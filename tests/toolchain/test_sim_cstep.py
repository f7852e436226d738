"""The simulator C-step (toolchain.gps.sim_cstep): improvements measured in the simulator itself
from each start's restored state, so the improved sequence realises what the C-step reports."""

import dataclasses
import json

import numpy as np
import pytest

from onboard.constants import REST_MAX_B, REST_MIN_B
from onboard.robot.layout import action_to_rest_lengths
from tests import shipped
from toolchain.controllers import OnnxPolicy, frame
from toolchain.gps.config import GpsConfig
from toolchain.gps.cstep import CStepConfig
from toolchain.gps.sampling import kl_weights
from toolchain.research.realise import main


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
    improved sequences, run again from the restored states by toolchain.research.realise, cost what the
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
    from sim.physics.worldspec import WorldSpec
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


def test_trajectory_labels_of_a_recorded_run_are_its_own_pairs():
    """Labels taken along a run (the states it reaches and the targets it commands) give the
    S-step the pairs the policy itself made there: its observation and its action, in the
    frame it chose, and SameTri duplicates of each."""
    from sim.physics.worldspec import WorldSpec
    from toolchain.gps.cstep import Labels
    from toolchain.gps.pairs import label_pairs
    from toolchain.gps.sim_cstep import collect_with_states

    ep = WorldSpec().build()
    ro, states = collect_with_states(ep, OnnxPolicy(shipped.policy().read_bytes()), 5, 6, 0.05)
    frames = [frame(ro.node_pos[t], ro.goal[t]) for t in range(ro.steps)]
    target = np.array(
        [action_to_rest_lengths(ro.action[t], frames[t], ep.cfg.robot.b) for t in range(ro.steps)]
    )
    lab = Labels(
        np.arange(ro.steps) % 2, ro.node_pos[: ro.steps], ro.node_vel[: ro.steps],
        ro.rest[: ro.steps], ro.bar_omega[: ro.steps], ro.goal[: ro.steps], target,
    )  # fmt: skip
    prec = np.stack([np.eye(24), 2 * np.eye(24)])
    y, u, lam = label_pairs(lab, prec, GpsConfig(same_tri=True))
    n = ro.steps
    assert len(y) == len(u) == len(lam) == 3 * n  # each, and two SameTri copies of it
    np.testing.assert_allclose(y[:n], ro.obs[:n], atol=1e-6)
    np.testing.assert_allclose(u[:n], np.clip(ro.action[:n], REST_MIN_B, REST_MAX_B), atol=1e-9)
    assert lam[1][0, 0] == 2.0 and lam[2][0, 0] == 1.0  # each label keeps its start's
    # the labels of start 1 alone, renumbered
    one = lab.rows(np.array([1]))
    assert np.all(one.point == 0) and len(one.point) == n // 2
    np.testing.assert_array_equal(one.node_pos, lab.node_pos[1::2])
    assert len(states) == n


def test_trajectory_labels_serve_the_s_step_from_the_same_c_step(tmp_path):
    """One simulator C-step for both label kinds (toolchain.research.realise keeps it): the improved
    sequences are the same, the trajectory labels give the S-step a pair for every step."""
    rc = main(
        [
            "--config", "configs/ablation/fast-blend.toml",
            "--policy", str(shipped.policy()),
            "--rollouts", "2", "--steps", "25", "--points", "2", "--workers", "1",
            "--t-sub", "4", "--cstep-method", "sim", "--s-step", "--s-step-points", "3",
            "--sim-labels", "start", "trajectory", "--epochs", "2", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert rc == 0
    start, traj = json.loads((tmp_path / "results.json").read_text())["variants"]
    assert (start["sim_labels"], traj["sim_labels"]) == ("start", "trajectory")
    assert start["realised"]["improved"] == traj["realised"]["improved"]
    assert start["c_step_stats"]["sim_runs"] == traj["c_step_stats"]["sim_runs"]
    assert traj["c_step_stats"]["sim_label_runs"] >= 3  # one replay per start
    # fast-blend duplicates SameTri (up to two copies of each); 4 labels per start but at a
    # divergence
    assert 3 <= start["s_step_pairs"] <= 3 * 3
    labels = traj["c_step_stats"]["sim_labels"]
    assert labels > 3 and labels <= traj["s_step_pairs"] <= 3 * labels
    assert traj["s_step_pairs"] > start["s_step_pairs"]
    assert start["epochs"] == traj["epochs"] == 2
