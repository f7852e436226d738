"""Rollout batch on the local pool against the same batch on Ray, same cores, one run:
``python -m toolchain.bench_backend`` (docs/cluster.md).

The batch is a Flat training iteration's rollouts (default 100 x 250 control steps, the QuickStep
shape of iteration 0, the seeds of iteration 0). The two backends alternate (``--rounds`` each),
so a slow spell of a shared machine hits both; the line printed is the ratio of the medians (Ray's
time / the pool's: 1.15 is a 15 % overhead; the pool's time includes starting its worker
processes and building their worlds, which it does on every call, as in every training
iteration), the per-rollout time on warm actors, and, from it, the estimated
rollout wall time of a Rough iteration of the paper's size (150 x 1000 steps; Rough runs at 0.60x
Flat's control-step rate, results/sim/README.md) on 16, 64 and 256 cores: an estimate, not a
measurement.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import statistics
import time

import numpy as np

from onboard import cli
from sim.physics.worldspec import WorldSpec
from toolchain import backend
from toolchain.backend import BackendConfig
from toolchain.controllers import QuickStepShape
from toolchain.pool import run_parallel
from toolchain.seeds import TRAINING
from toolchain.store import quickstep_file

ROUGH_RATE = 0.60  # Rough's control steps/s relative to Flat's (results/sim/README.md)


def _batch(workers: int, rollouts: int, steps: int) -> float:
    from toolchain.gps.train import _collect

    u = np.asarray(json.loads(quickstep_file("normal").read_text())["u_bar_b"])
    spec = QuickStepShape(u)
    seeds = [TRAINING + i for i in range(rollouts)]
    t0 = time.perf_counter()
    out = list(run_parallel(WorldSpec(), _collect, [(spec, s, steps) for s in seeds], workers))
    assert len(out) == rollouts
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = cli.ArgumentParser(
        prog="python -m toolchain.bench_backend",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--rollouts", type=cli.integer(1, 10_000), default=100)
    p.add_argument("--steps", type=cli.integer(1, 10_000), default=250)
    p.add_argument("--cores", type=cli.integer(1, 1024), default=2)
    p.add_argument("--rounds", type=cli.integer(1, 20), default=2)
    a = p.parse_args(argv)
    import ray

    from toolchain import ray_backend

    ray.init(num_cpus=a.cores, include_dashboard=False, logging_level=logging.ERROR)
    local_s, ray_s = [], []
    try:
        # the actors are built (and the world loaded) once, as in a training run's iterations
        backend.configure(BackendConfig("ray"))
        _batch(a.cores, a.cores, 1)
        for r in range(a.rounds):
            backend.configure(BackendConfig("local"))
            local_s.append(_batch(a.cores, a.rollouts, a.steps))
            backend.configure(BackendConfig("ray"))
            ray_s.append(_batch(a.cores, a.rollouts, a.steps))
            print(f"round {r + 1}: local {local_s[-1]:.1f} s, ray {ray_s[-1]:.1f} s", flush=True)
    finally:
        backend.configure(BackendConfig())
        ray_backend.shutdown()
    lo, ra = statistics.median(local_s), statistics.median(ray_s)
    # CPU seconds per rollout on warm actors (the pool's time also holds its workers' start,
    # which it pays on every call)
    per_rollout = ra * a.cores / a.rollouts
    rough_task = per_rollout * (1000 / a.steps) / ROUGH_RATE
    est = {n: math.ceil(150 / n) * rough_task for n in (16, 64, 256)}
    print(
        f"bench_backend: rollouts={a.rollouts} steps={a.steps} cores={a.cores} "
        f"local_s={lo:.1f} ray_s={ra:.1f} ratio={ra / lo:.3f} "
        f"target={'met' if ra / lo <= 1.15 else 'NOT met'} (<= 1.15) "
        f"per_rollout_cpu_s={per_rollout:.2f}"
    )
    print(
        "estimate, Rough iteration rollouts (150 x 1000 steps): "
        + ", ".join(f"{n} cores {s:.0f} s" for n, s in est.items())
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
