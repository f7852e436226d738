"""QuickStep baseline search (paper Sec. 6.6): the cross-entropy method over one constant reduced
shape u_bar, maximising mean progress along a commanded heading in short simulated trials.

Deterministic for a given seed. Usage: ``python -m toolchain quickstep --system normal``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolchain.controllers import quickstep
from toolchain.evaluate import run_trial
from toolchain.pool import WorldSpec, run_parallel


@dataclass(frozen=True)
class CemConfig:
    iterations: int = 6
    population: int = 24
    elite: int = 6
    trials: int = 2
    trial_s: float = 15.0
    init_mean_b: float = 0.55
    init_std_b: float = 0.12
    min_std_b: float = 0.02
    seed: int = 0


def _score(ep: object, u: np.ndarray, seed: int, duration_s: float, heading: float) -> float:
    r = run_trial(
        ep,
        quickstep(u, ep.cfg.robot.b),
        seed,
        duration_s,  # type: ignore[attr-defined]
        constant_heading=True,
        heading_rad=heading,
    )
    return r.distance_m / max(r.duration_s, 1e-9)


def search(
    spec: WorldSpec, cfg: CemConfig = CemConfig(), workers: int | None = None, log: object = print
) -> tuple[np.ndarray, list[dict[str, float]]]:
    """Returns the best mean shape and the per-iteration history."""
    rng = np.random.default_rng(cfg.seed)
    mean = np.full(24, cfg.init_mean_b)
    std = np.full(24, cfg.init_std_b)
    history = []
    for it in range(cfg.iterations):
        pop = np.clip(mean + std * rng.normal(size=(cfg.population, 24)), 0.25, 0.75)
        seeds = [
            (1000 * cfg.seed + 7919 * it + k, rng.uniform(-np.pi, np.pi)) for k in range(cfg.trials)
        ]
        args = [(u, s, cfg.trial_s, h) for u in pop for s, h in seeds]
        scores = (
            np.array(list(run_parallel(spec, _score, args, workers)))
            .reshape(cfg.population, cfg.trials)
            .mean(1)
        )
        elite = pop[np.argsort(scores)[::-1][: cfg.elite]]
        mean, std = elite.mean(0), np.maximum(elite.std(0), cfg.min_std_b)
        rec = {
            "iteration": it,
            "best_m_s": float(scores.max()),
            "mean_m_s": float(scores.mean()),
            "elite_m_s": float(np.sort(scores)[::-1][: cfg.elite].mean()),
        }
        history.append(rec)
        log(
            f"quickstep iter {it}: best {100 * rec['best_m_s']:.1f} cm/s, elite {100 * rec['elite_m_s']:.1f} cm/s, "
            f"mean {100 * rec['mean_m_s']:.1f} cm/s"
        )  # type: ignore[operator]
    return mean, history
