"""Smoke test of GPS-SyNC iterations on a tiny configuration."""

import dataclasses

import numpy as np
import pytest

from sim.physics.worldspec import WorldSpec
from tests import shipped
from toolchain.controllers import QuickStepShape
from toolchain.gps.config import GpsConfig
from toolchain.gps.cstep import CStepConfig
from toolchain.gps.train import GpsState, iteration


def test_two_tiny_iterations_run_and_report():
    cfg = GpsConfig(
        rollouts=4,
        steps=40,
        epochs=5,
        cstep=CStepConfig(t_sub=5, components=2, min_class_points=30),
    )
    net, m0 = iteration(WorldSpec(), None, 0, cfg, workers=1)
    # the second with half its rollouts noise-free (clean_rollouts)
    net, m1 = iteration(WorldSpec(), net, 1, dataclasses.replace(cfg, clean_rollouts=2), workers=1)
    for m in (m0, m1):
        assert m["pairs"] > 100 and np.isfinite(m["sample_cost"]) and np.isfinite(m["s_step_loss"])
        assert m["points"] > 50
    print(m0, m1)


def test_a_clean_rollout_applies_the_controllers_actions_without_noise():
    from toolchain.gps.train import _collect

    ep = WorldSpec().build()
    u = np.full(24, 0.55)
    u[:6] = 0.4
    clean = _collect(ep, QuickStepShape(u), 3, 15, 0.0)
    noisy = _collect(ep, QuickStepShape(u), 3, 15)
    assert np.array_equal(clean.action, np.broadcast_to(u, clean.action.shape))
    assert not np.allclose(noisy.action, u)
    with pytest.raises(ValueError, match="clean_rollouts"):
        GpsConfig(rollouts=4, clean_rollouts=5)


SMOKE = """
system = "normal"
terrain = "flat"
iterations = 2
rollouts = 16
steps = 150
epochs = 40
init_quickstep = "{QS}"
max_points = 600
""".replace("{QS}", shipped.quickstep_json())


def test_two_small_iterations_improve_under_the_local_models_within_the_kl_step(tmp_path):
    """Issue 6's smoke test of the whole loop (rollouts, C-step, S-step, resume files): each
    C-step's improved controller has a lower expected cost than the sampling one under the
    fitted local models, it moved by the KL step asked for (Eq. 12: the bound is active), and
    the S-step fitted its actions.

    The rollouts of a 16 x 150-step iteration are too few to show the improvement on the robot
    reliably: 0.668 -> 0.654 with the libraries of 2026-12-12, 0.668 -> 0.676 with those of
    2026-12-16 (scikit-learn 1.9.1, numpy 2.4.6) on the same seeds. That the trained policies
    roll better than QuickStep is asserted on the shipped policies
    (test_controllers_evaluate.py) and measured in the training runs of the results store."""
    from toolchain.gps.run import train_run

    m = train_run(SMOKE, tmp_path / "run", progress=False)
    assert len(m) == 2
    for it in m:
        assert it["predicted_cost_new"] < 0.8 * it["predicted_cost_sampling"], it
        assert abs(it["kl_mean"] - 2.0) < 0.2, it  # the default step_kl of 2
        assert it["s_step_loss"] < 0.1 and it["mean_change_b"] > 0.005, it
    assert np.isfinite(m[1]["sample_cost"]) and m[1]["speed_to_goal_cm_s"] > 0
    assert (tmp_path / "run" / "policy-001.onnx").exists()


def test_the_paper_options_run_a_tiny_iteration_each():
    """NeighborTri duplication, the precision-weighted S-step, the GMM surrogate of the sampling
    policy and the adapted KL step (issue 16) on the tiny configuration: they run, give finite
    numbers, and do what they say (more pairs; the step moves)."""
    base = dict(rollouts=4, steps=40, epochs=3)
    small = CStepConfig(t_sub=5, components=2, min_class_points=30)
    plain = GpsConfig(**base, cstep=small)
    net, m_plain = iteration(WorldSpec(), None, 0, plain, workers=1)
    paper = GpsConfig(
        **base,
        neighbor_tri=True,
        s_step_weighting="precision",
        adapt_step=True,
        cstep=CStepConfig(t_sub=5, components=2, min_class_points=30, sampling="gmm"),
    )
    net2, m0 = iteration(WorldSpec(), None, 0, paper, workers=1)
    assert m0["pairs"] > m_plain["pairs"], "NeighborTri adds the neighbouring frames"
    assert np.isfinite(m0["s_step_loss"]) and m0["points"] == m_plain["points"]
    assert m0["predicted_cost_new"] < m0["predicted_cost_sampling"]
    net2, m1 = iteration(WorldSpec(), net2, 1, paper, workers=1, prev=GpsState.after(m0))
    assert m1["step_kl"] != m0["step_kl"] and 0.25 <= m1["step_kl"] <= 16.0
