"""An evaluation as ``toolchain eval`` runs it (paper Sec. 7.1 metrics, ``toolchain.evaluate``):
the trials of one controller on one world, in worker processes, and the files written from them
(``table.md``, ``results.json``, ``tracks.npz``, ``tracks.png``). ``scripts/robustness.py`` runs the same
trials."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard.provenance import provenance
from sim.physics.terrain import ROUGH_MEAN_SLOPE_DEG
from sim.physics.worldspec import WorldSpec
from toolchain.controllers import ControllerSpec, WithStall
from toolchain.evaluate import TABLE_HEADER, eval_seeds, plot_tracks, summarise, table_row
from toolchain.fingerprint import controller_fingerprint, trial_fingerprint
from toolchain.pool import run_parallel
from toolchain.store import write_tracks

HEADING_SEED = 0  # the constant-heading trials' headings: one fixed draw for every controller


def trial(
    ep: Any, spec: ControllerSpec, seed: int, seconds: float, constant: bool, heading: float
) -> tuple[Any, list[list[float]]]:
    """One evaluation trial in a worker: the controller ``spec`` builds, from reset ``seed``;
    returns the trial's result and the waypoints it reached or missed (plus two), for the
    ground-track plot."""
    from toolchain.evaluate import run_trial

    ctrl = spec.build(ep)
    # the terrain's own task (``Episode.reset``): on Ascent the uphill one (toolchain.ascent)
    r = run_trial(ep, ctrl, seed, seconds, constant_heading=constant, heading_rad=heading)
    shown = max(len(r.waypoints_hit) + len(r.waypoints_missed) + 2, 2)
    return r, ep.tracker.points[:shown].tolist()


@dataclass(frozen=True)
class EvalJob:
    spec: ControllerSpec
    world: WorldSpec
    trials: int
    seconds: float
    seed_base: int
    constant_heading: bool = False

    @property
    def seeds(self) -> list[int]:
        return eval_seeds(self.trials, self.seed_base)

    def args(self) -> list[tuple[Any, ...]]:
        headings = np.random.default_rng(HEADING_SEED).uniform(-np.pi, np.pi, self.trials)
        return [
            (self.spec, s, self.seconds, self.constant_heading, float(h))
            for s, h in zip(self.seeds, headings, strict=True)
        ]


@dataclass
class EvalRun:
    results: list[Any] = field(default_factory=list)
    paths: list[np.ndarray] = field(default_factory=list)
    interrupted: bool = False  # Ctrl-C: the trials that finished are kept
    wall_s: float = 0.0


def run_job(
    job: EvalJob, workers: int | None = None, on_trial: Callable[[], object] | None = None
) -> EvalRun:
    """The job's trials, in order; Ctrl-C stops it and keeps the trials that finished."""
    run = EvalRun()
    t0 = time.perf_counter()
    try:
        for r, wp in run_parallel(job.world, trial, job.args(), workers):
            run.results.append(r)
            run.paths.append(np.array(wp))
            if on_trial is not None:
                on_trial()
    except KeyboardInterrupt:
        run.interrupted = True
    run.wall_s = time.perf_counter() - t0
    return run


def task_label(job: EvalJob, run: EvalRun, onboard_sensing: bool, oracle: Any, perturb: Any) -> str:
    """How the trials were run, in words (the table's first line and ``results.json``)."""
    if job.constant_heading:
        task = "constant heading"
    elif job.world.terrain == "ascent":
        task = f"uphill waypoints, {job.world.slope_deg:g} degrees"
    else:
        task = "waypoints"
    if isinstance(job.spec, WithStall):
        r = job.spec.rule.as_dict()
        task += f", stall kick {r['angle_deg']:g} degrees for {r['kick_s']:g} s"
        task += f" after {r['after_s']:g} s"
    if job.world.terrain == "rough" and job.world.rough_slope_deg != ROUGH_MEAN_SLOPE_DEG:
        task += f", rough with mean facet slope {job.world.rough_slope_deg:g} degrees"
    if job.world.terrain == "rough" and job.world.rough_field is not None:
        spacing, corr, fine = job.world.rough_field
        task += f", rough field on a {spacing:g} m grid, {corr:g} m correlation, {fine:g} fine"
    if onboard_sensing:
        task += ", onboard sensing"
        if oracle:
            task += f" (true {' and '.join(oracle)})"
    if perturb.active:
        task += f", perturbed ({perturb.describe()})"
    if run.interrupted:
        task += f", interrupted after {len(run.results)} of {job.trials} trials"
    return task


def write_job(
    out: Path,
    job: EvalJob,
    run: EvalRun,
    name: str,
    train_test: str,
    task: str,
    perturb: Any,
    command: str,
) -> tuple[str, dict[str, Any]]:
    """``table.md``, ``results.json``, ``tracks.npz`` and ``tracks.png`` (on Ascent also ``waypoints.png``) in
    ``out``; returns the table row and what ``results.json`` holds."""
    seeds = job.seeds[: len(run.results)]
    s = summarise(run.results)
    row = table_row(name, train_test, s)
    w = job.world
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(
        f"{len(run.results)} trials × {job.seconds:g} s, {w.terrain}, {task}, seeds {seeds[0]}..{seeds[-1]}\n\n"
        f"{TABLE_HEADER}\n{row}\n\nwall time {run.wall_s:.0f} s; command: {command}\n"
    )
    doc = {
        "controller": name,
        "system": w.system,
        "terrain": w.terrain,
        "task": task,
        "perturb": dict(perturb.pairs()),
        "trials": len(run.results),
        "trials_asked": job.trials,
        "seconds": job.seconds,
        "seeds": seeds,
        "wall_s": round(run.wall_s, 1),
        "summary": s,
        # the tracks go to tracks.npz (toolchain.store): a 64-trial evaluation stays small
        "per_trial": [
            {k: v for k, v in r.as_dict().items() if k != "track_xy"} for r in run.results
        ],
        "command": command,
        "provenance": provenance(
            seed_base=seeds[0],  # the first seed is the base (None: the standard seeds)
            fingerprint={
                **trial_fingerprint(w, seeds[0], job.constant_heading, float(job.args()[0][4])),
                "controller": controller_fingerprint(job.spec),
            },
        ),
    }
    if w.terrain != "flat":
        doc["terrain_seed"] = w.terrain_seed
    if w.terrain == "rough":
        doc["rough_slope_deg"] = w.rough_slope_deg
        if w.rough_field is not None:
            from sim.physics.terrain import ROUGH_FIELD_KEYS

            doc["rough_field"] = dict(zip(ROUGH_FIELD_KEYS, w.rough_field, strict=True))
    if w.terrain == "ascent" and not job.constant_heading:
        from sim.physics.waypoints import WaypointConfig
        from toolchain import ascent

        doc["slope_deg"] = w.slope_deg
        doc["ascent"] = ascent.summary(
            [r.waypoints_hit for r in run.results], WaypointConfig().uphill_count
        )
        ascent.plot_histograms([doc], out / "waypoints.png")
    (out / "results.json").write_text(json.dumps(doc, indent=1) + "\n")
    write_tracks(out, seeds, [r.track_xy for r in run.results])
    title = f"{name} on {w.system}/{w.terrain} ({task})"
    plot_tracks(run.results, run.paths, out / "tracks.png", title)
    return row, doc
