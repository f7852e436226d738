"""Worker processes that each own one simulator (one per core by default).

Tasks are (controller spec, seed, duration, task kind) tuples; workers build their Episode once.
Ctrl-C terminates the pool cleanly. With the ``ray`` backend configured (``toolchain.backend``)
the same calls run on a Ray cluster instead (``toolchain.ray_backend``), with the same results.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from sim.physics.worldspec import WorldSpec

_EPISODE: Any = None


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
    tasks_per_worker: int | None = None,
) -> Iterator[Any]:
    """Yield ``fn(episode, *args)`` for each args, in order, computed in worker processes
    (``workers`` of them; 1: in this process), or on the configured Ray cluster.
    ``tasks_per_worker``: a worker process is replaced by a fresh one (its world built again)
    after that many tasks, for tasks whose memory the simulator does not give back
    (``sim.physics.world.Physics.restore``)."""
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
    pool = mp.get_context("spawn").Pool(
        n, initializer=_init_worker, initargs=(spec,), maxtasksperchild=tasks_per_worker
    )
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
