"""Choose the frame rule a QuickStep shape is steered with (``onboard.robot.selection``).

A grid over the Delta track offset and the hysteresis margin, each setting scored by the mean
waypoint hits of the shape on validation trials (reset seeds from ``VALIDATION_SEED_BASE``, not
the evaluation's), ties broken by forward speed. The shape itself is not changed. Usage:
``python -m toolchain steer --quickstep results/quickstep/normal.json``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.robot.selection import SelectionRule
from sim.physics.worldspec import WorldSpec
from toolchain.controllers import quickstep
from toolchain.evaluate import run_trial
from toolchain.pool import run_parallel
from toolchain.seeds import VALIDATION

VALIDATION_SEED_BASE = VALIDATION


@dataclass(frozen=True)
class GridPoint:
    delta_track_deg: float
    hysteresis_deg: float
    hits: float
    misses: float
    forward_cm_s: float

    def as_dict(self) -> dict[str, float]:
        return {k: round(float(v), 4) for k, v in self.__dict__.items()}


def _trial(
    ep: Any, u: np.ndarray, rule: dict[str, float], seed: int, seconds: float
) -> tuple[int, int, float]:
    ctrl = quickstep(u, ep.cfg.robot.b, SelectionRule.from_dict(rule))
    r = run_trial(ep, ctrl, seed, seconds)
    return r.hits, r.misses, r.forward_cm_s


def grid_search(
    spec: WorldSpec,
    u_bar: np.ndarray,
    offsets_deg: Sequence[float],
    hysteresis_deg: Sequence[float],
    trials: int,
    seconds: float,
    seed_base: int = VALIDATION_SEED_BASE,
    workers: int | None = None,
    progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
) -> tuple[SelectionRule, list[GridPoint]]:
    """Score every (offset, hysteresis) pair on the same trials; returns the best rule and all."""
    for o in offsets_deg:
        SelectionRule.from_dict({"delta_track_deg": o})  # range checks before any simulation
    for h in hysteresis_deg:
        SelectionRule.from_dict({"hysteresis_deg": h})
    grid = [(float(o), float(h)) for o in offsets_deg for h in hysteresis_deg]
    seeds = [seed_base + i for i in range(trials)]
    args = [
        (u_bar, {"delta_track_deg": o, "hysteresis_deg": h}, s, seconds)
        for o, h in grid
        for s in seeds
    ]
    results: Iterable[Any] = run_parallel(spec, _trial, args, workers)
    if progress is not None:
        results = progress(results, len(args))
    flat = np.array(list(results), dtype=np.float64).reshape(len(grid), trials, 3)
    points = [
        GridPoint(o, h, *(float(x) for x in flat[k].mean(axis=0))) for k, (o, h) in enumerate(grid)
    ]
    best = max(points, key=lambda p: (p.hits, p.forward_cm_s))
    return SelectionRule.from_dict(
        {"delta_track_deg": best.delta_track_deg, "hysteresis_deg": best.hysteresis_deg}
    ), points
