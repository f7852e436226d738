"""QuickStep baseline search (paper Sec. 6.6): the cross-entropy method over one constant reduced
shape u_bar, maximising mean progress along a commanded heading in short simulated trials.

Every candidate of every iteration is scored on the same trials (common random numbers: the
same reset seeds and headings), which keeps the noisy objective comparable across iterations.
Deterministic for a given seed. Usage: ``python -m toolchain quickstep --system normal``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from onboard.constants import REST_MAX_B, REST_MIN_B
from sim.physics.episode import Episode
from sim.physics.worldspec import WorldSpec
from toolchain.controllers import quickstep
from toolchain.evaluate import run_trial
from toolchain.pool import run_parallel


@dataclass(frozen=True)
class CemConfig:
    iterations: int = 10
    population: int = 24
    elite: int = 6
    trials: int = 6
    trial_s: float = 20.0
    init_mean_b: float = 0.55
    init_std_b: float = 0.12
    min_std_b: float = 0.02
    seed: int = 0
    task: str = (
        "heading"  # "heading": progress along a constant heading; "waypoints": forward speed
    )


def _score(
    ep: Episode, u: np.ndarray, seed: int, duration_s: float, heading: float, task: str = "heading"
) -> float:
    if task == "waypoints":  # forward speed toward the active waypoint on a meandering path
        w = run_trial(ep, quickstep(u, ep.cfg.robot.b), seed, duration_s)
        return w.forward_cm_s / 100.0
    r = run_trial(
        ep,
        quickstep(u, ep.cfg.robot.b),
        seed,
        duration_s,
        constant_heading=True,
        heading_rad=heading,
    )
    return r.distance_m / max(r.duration_s, 1e-9)


def search(
    spec: WorldSpec,
    cfg: CemConfig = CemConfig(),
    workers: int | None = None,
    log: object = print,
    init: np.ndarray | None = None,
    init_std_b: float | None = None,
    on_trial: Callable[[], object] | None = None,
) -> tuple[np.ndarray, list[dict[str, float]]]:
    """Returns the best shape found (highest score on the common trials) and the history.

    ``init`` continues from an earlier result (its shape as the first mean, ``init_std_b`` as the
    spread), so a search can be resumed or refined. ``on_trial`` is called after every scored
    trial (a progress bar).
    """
    rng = np.random.default_rng(cfg.seed)
    mean = (
        np.full(24, cfg.init_mean_b) if init is None else np.asarray(init, dtype=np.float64).copy()
    )
    std = np.full(24, cfg.init_std_b if init_std_b is None else init_std_b)
    history = []
    best_u, best_score = mean.copy(), -np.inf
    seeds = [
        (100_000 + 1000 * cfg.seed + k, float(rng.uniform(-np.pi, np.pi)))
        for k in range(cfg.trials)
    ]
    for it in range(cfg.iterations):
        pop = np.clip(mean + std * rng.normal(size=(cfg.population, 24)), REST_MIN_B, REST_MAX_B)
        pop[0] = mean  # the current mean is always re-scored on the same trials
        args = [(u, s, cfg.trial_s, h, cfg.task) for u in pop for s, h in seeds]
        done = []
        for score in run_parallel(spec, _score, args, workers):
            done.append(score)
            if on_trial is not None:
                on_trial()
        scores = np.array(done).reshape(cfg.population, cfg.trials).mean(1)
        if scores.max() > best_score:
            best_score, best_u = float(scores.max()), pop[int(np.argmax(scores))].copy()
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
            f"mean {100 * rec['mean_m_s']:.1f} cm/s",
            flush=True,
        )  # type: ignore[operator]
    return best_u, history
