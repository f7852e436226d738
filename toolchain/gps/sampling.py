"""The step of sampling-based trajectory optimisation that the simulator C-step
(``toolchain.gps.sim_cstep``) and the planner (``toolchain.planner``) share: the weights of the
sampled sequences under a KL trust region (as relative entropy policy search bounds its step)."""

from __future__ import annotations

import numpy as np


def kl_weights(cost: np.ndarray, kl: float) -> np.ndarray:
    """Weights ``exp(-J / lambda)`` normalised, with ``lambda`` such that their KL divergence
    from the uniform weights is ``kl`` nats (at most ``log n``: all weight on the cheapest);
    runs that diverged (inf) get none."""
    ok = np.isfinite(cost)
    w = np.zeros(len(cost))
    if not ok.any():
        return w
    c = cost[ok] - cost[ok].min()
    n = int(ok.sum())
    if n == 1 or np.ptp(c) == 0.0:
        w[ok] = 1.0 / n
        return w
    target = min(kl, np.log(n) - 1e-9)

    def weights(log_lam: float) -> np.ndarray:
        p = np.exp(-c / np.exp(log_lam))
        return p / p.sum()

    def divergence(p: np.ndarray) -> float:
        return float(np.sum(p * np.log(np.maximum(p * n, 1e-300))))

    lo, hi = np.log(np.ptp(c)) - 20.0, np.log(np.ptp(c)) + 20.0  # KL falls as lambda grows
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if divergence(weights(mid)) > target:
            lo = mid
        else:
            hi = mid
    w[ok] = weights(hi)
    return w
