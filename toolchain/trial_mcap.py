"""A trial of ``toolchain eval`` as MCAP, for Foxglove's 3D panel (``toolchain eval --mcap DIR``;
``docs/telemetry.md``): the trial is run again in this process from its seed, with the same
controller and world, and every control step kept (the evaluation's workers keep only the
track); the file is ``sim.render``'s scene: the terrain under the track once, the waypoints, the
constant heading where the task has one, then the robot (bars, cables by rest length, bottom
face) a control step. A controller that is not bit-reproducible (the planner) can take another
path than the evaluated trial; the line printed says when the re-run's hits and misses differ.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from toolchain.eval_job import EvalJob


def write_trial_mcap(job: EvalJob, index: int, out_dir: Path) -> tuple[Path, Any]:
    """Run trial ``index`` of ``job`` again, recorded, and write ``out_dir/trial-SEED.mcap``;
    the file and the re-run's ``TrialResult``."""
    from sim.render import Frame, Recording, write_mcap
    from toolchain.evaluate import run_trial

    spec, seed, seconds, constant, heading = job.args()[index]
    ep = job.world.build()
    ctrl = spec.build(ep)
    frames: list[Frame] = []
    result = run_trial(ep, ctrl, seed, seconds, constant, heading,
                       on_step=lambda step: frames.append(Frame.of(ep, step)))  # fmt: skip
    rec = Recording(frames, ep.tracker.points, list(ep.tracker.events), ep.terrain)
    out = Path(out_dir) / f"trial-{seed}.mcap"
    write_mcap(rec, out, ep.cfg.robot.rest_bounds_m, heading_rad=heading if constant else None)
    return out, result


def write_trial_mcaps(job: EvalJob, evaluated: list[Any], count: int, out_dir: Path) -> list[Path]:
    """The first ``count`` trials of ``job`` as MCAP (one line each: the file, and whether the
    re-run reached what the evaluated trial did)."""
    written = []
    for i in range(min(count, len(evaluated))):
        path, r = write_trial_mcap(job, i, out_dir)
        was = evaluated[i]
        same = (r.hits, r.misses) == (was.hits, was.misses)
        note = "as evaluated" if same else f"evaluated {was.hits} hits, {was.misses} misses"
        print(f"eval: wrote {path} ({r.hits} hits, {r.misses} misses; {note})")
        written.append(path)
    return written
