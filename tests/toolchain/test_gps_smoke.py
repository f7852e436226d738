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
