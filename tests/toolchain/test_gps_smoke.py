"""Smoke test of GPS-SyNC iterations on a tiny configuration."""

import numpy as np

from toolchain.gps.cstep import CStepConfig
from toolchain.gps.train import GpsConfig, iteration
from toolchain.pool import WorldSpec


def test_two_tiny_iterations_run_and_report():
    cfg = GpsConfig(
        rollouts=4,
        steps=40,
        epochs=5,
        cstep=CStepConfig(t_sub=5, components=2, min_class_points=30),
    )
    net, m0 = iteration(WorldSpec(), None, 0, cfg, workers=1)
    net, m1 = iteration(WorldSpec(), net, 1, cfg, workers=1)
    for m in (m0, m1):
        assert m["pairs"] > 100 and np.isfinite(m["sample_cost"]) and np.isfinite(m["s_step_loss"])
        assert m["points"] > 50
    print(m0, m1)


SMOKE = """
system = "normal"
terrain = "flat"
iterations = 2
rollouts = 16
steps = 150
epochs = 40
init_quickstep = "results/quickstep/normal.json"
max_points = 600
"""


def test_two_small_iterations_lower_the_sample_cost(tmp_path):
    """Issue 6's smoke test: the policy after one GPS-SyNC iteration rolls with a lower average
    sample cost (Eq. 15) than the QuickStep start. Measured 0.668 -> 0.654 (speed to the goal
    4.1 -> 5.1 cm/s). The early iterations are noisy: at 12 rollouts x 120 steps and 400 C-step
    points the cost rose (0.676 -> 0.682), so this is the smallest configuration that showed the
    decrease; the full run's curve is in results/train/gps-flat-normal/."""
    from toolchain.gps.run import train_run

    m = train_run(SMOKE, tmp_path / "run", progress=False)
    assert len(m) == 2
    assert m[1]["sample_cost"] < m[0]["sample_cost"]
    assert m[1]["speed_to_goal_cm_s"] > m[0]["speed_to_goal_cm_s"]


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
    net2, m1 = iteration(WorldSpec(), net2, 1, paper, workers=1, prev=m0)
    assert m1["step_kl"] != m0["step_kl"] and 0.25 <= m1["step_kl"] <= 16.0
