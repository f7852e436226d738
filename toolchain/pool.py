"""Worker processes that each own one simulator (one per core by default).

Tasks are (controller spec, seed, duration, task kind) tuples; workers build their Episode once.
Ctrl-C terminates the pool cleanly. With the ``ray`` backend configured (``toolchain.backend``)
the same calls run on a Ray cluster instead (``toolchain.ray_backend``), with the same results.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from sim.terrain import ROUGH_MEAN_SLOPE_DEG

_EPISODE: Any = None


@dataclass(frozen=True)
class WorldSpec:
    """Enough to build the same Episode in every worker (picklable)."""

    system: str = "normal"
    terrain: str = "flat"
    terrain_seed: int = 0
    slope_deg: float = 25.0
    rough_slope_deg: float = ROUGH_MEAN_SLOPE_DEG  # rough: the mean facet slope (paper: 44)
    # rough: another field's (grid spacing m, correlation length m, 0.25 m share); None: shipped
    rough_field: tuple[float, float, float] | None = None
    # a robot whose IMUs are not mounted as designed (sim.sensors.mount_errors); None: as designed
    imu_mount_seed: int | None = None
    imu_clocking_deg: float = 20.0
    imu_tilt_deg: float = 3.0
    # reality-gap perturbations, (name, scale) pairs of sim.perturb.Perturbation; (): none
    perturb: tuple[tuple[str, float], ...] = ()

    def ground(self) -> Any:
        """The terrain (``sim.terrain.Terrain``) every episode of this world runs on."""
        from sim import terrain as terrains

        return terrains.make(
            self.terrain, self.terrain_seed, self.slope_deg, self.rough_slope_deg, self.rough_field
        )

    def build(self) -> Any:
        import numpy as np

        from sim.episode import Episode
        from sim.params import SimConfig, system
        from sim.perturb import Perturbation
        from sim.sensors import mount_errors

        mount = None
        if self.imu_mount_seed is not None:
            rng = np.random.default_rng(self.imu_mount_seed)
            mount = mount_errors(rng, self.imu_clocking_deg, self.imu_tilt_deg)
        return Episode(
            SimConfig(system=system(self.system)),
            self.ground(),
            mount_error=mount,
            perturb=Perturbation.from_pairs(self.perturb) if self.perturb else None,
        )


def _init(spec: WorldSpec) -> None:
    global _EPISODE
    _EPISODE = spec.build()


def _init_worker(spec: WorldSpec) -> None:
    """A worker process: Ctrl-C (SIGINT, sent to the whole process group) is the parent's to
    handle; the worker ignores it and is terminated by the parent (no traceback per worker)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _init(spec)


def _call(job: tuple[Callable[..., Any], tuple[Any, ...]]) -> Any:
    fn, args = job
    return fn(_EPISODE, *args)


def default_workers() -> int:
    return max(
        1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    )


def run_parallel(
    spec: WorldSpec,
    fn: Callable[..., Any],
    arg_list: Iterable[tuple[Any, ...]],
    workers: int | None = None,
) -> Iterator[Any]:
    """Yield ``fn(episode, *args)`` for each args, in order, computed in worker processes
    (``workers`` of them; 1: in this process), or on the configured Ray cluster."""
    from toolchain import backend

    jobs = [(fn, tuple(a)) for a in arg_list]
    cfg = backend.current()
    if cfg.kind == "ray":
        from toolchain import ray_backend

        yield from ray_backend.run(spec, jobs, cfg)
        return
    n = workers or default_workers()
    if n == 1:
        _init(spec)
        for j in jobs:
            yield _call(j)
        return
    pool = mp.get_context("spawn").Pool(n, initializer=_init_worker, initargs=(spec,))
    try:
        yield from pool.imap(_call, jobs)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def map_plain(fn: Callable[[Any], Any], items: list[Any], workers: int = 1) -> list[Any]:
    """``[fn(x) for x in items]``, on ``workers`` processes (spawned for this call; 1: in this
    process), or as tasks on the configured Ray cluster. ``fn`` must be a module-level function."""
    from toolchain import backend

    cfg = backend.current()
    if cfg.kind == "ray":
        from toolchain import ray_backend

        return ray_backend.map_plain(fn, items, cfg)
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    import concurrent.futures as cf

    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        return list(ex.map(fn, items))
