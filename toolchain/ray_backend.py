"""The ``ray`` backend (``toolchain.backend``, ``docs/cluster.md``): ``toolchain.pool``'s work as
Ray tasks. Imported only when that backend is configured; needs the ``cluster`` extra.

* ``run``: ``fn(episode, *args)`` for every job, in order, on simulator actors (one CPU each,
  ``SimWorker``) that build the world's Episode once and are kept for the next call with the same
  world (a training run's iterations reuse them; a call with another world replaces them, so
  that actors never hold the CPUs another world's actors wait for). An argument object that
  several jobs share (the policy's ONNX bytes, a bundle path and its weights) goes to the object
  store once per call and reaches each node once, not once per task.
* ``map_plain``: ``fn(item)`` for every item, in order (the C-step's LQG chunks), on the same
  actors when there are some (they hold the CPUs), else as plain tasks.

Fault tolerance is Ray's: an actor whose process or node dies is restarted (on any node with a
free CPU) and its unfinished calls are retried there (``max_restarts`` / ``max_task_retries``
-1); a plain task is retried up to ``TASK_RETRIES`` times. Every job is a pure function of its
arguments (the seeds are in them), so a retried job gives the same result.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from typing import Any

import ray
from ray.util import ActorPool

from sim.physics.worldspec import WorldSpec
from toolchain.backend import BackendConfig

TASK_RETRIES = 3

_actors: dict[WorldSpec, list[Any]] = {}


def ensure_init(cfg: BackendConfig) -> None:
    """Connect to the configured cluster (or start a Ray instance for this process) once."""
    if not ray.is_initialized():
        ray.init(
            address=cfg.address or None,
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=True,
        )


@ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=-1)
class SimWorker:
    """One simulator, built once from its ``WorldSpec``."""

    def __init__(self, spec: WorldSpec) -> None:
        self.episode = spec.build()

    def call(self, fn: Callable[..., Any], args: tuple[Any, ...], *shared: Any) -> Any:
        # the shared objects arrive resolved (top-level ObjectRefs); put them back in place
        full = tuple(shared[a.index] if isinstance(a, _Shared) else a for a in args)
        return fn(self.episode, *full)

    def plain(self, fn: Callable[[Any], Any], item: Any) -> Any:
        return fn(item)


class _Shared:
    """Placeholder for the ``index``-th shared argument of a call."""

    def __init__(self, index: int) -> None:
        self.index = index


def _workers(cfg: BackendConfig) -> int:
    if cfg.workers is not None:
        return cfg.workers
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def describe(cfg: BackendConfig) -> dict[str, object]:
    """The simulator actors a call will make and the cluster's live nodes (``backend.jsonl``)."""
    ensure_init(cfg)
    nodes: list[dict[str, Any]] = ray.nodes()  # type: ignore[no-untyped-call]
    return {"workers": _workers(cfg), "nodes": len([n for n in nodes if n.get("Alive")])}


def actors_for(spec: WorldSpec, cfg: BackendConfig) -> list[Any]:
    """The simulator actors of ``spec`` (made on first use, then reused)."""
    ensure_init(cfg)
    if spec not in _actors:
        for old in _actors.values():  # another world's: free their CPUs first
            for a in old:
                ray.kill(a)
        _actors.clear()
        _actors[spec] = [SimWorker.remote(spec) for _ in range(_workers(cfg))]  # type: ignore[attr-defined]
    return _actors[spec]


def _share(jobs: list[tuple[Callable[..., Any], tuple[Any, ...]]]) -> tuple[list[Any], list[Any]]:
    """Each argument object that more than one job holds (by identity) is put in the object
    store once; returns the jobs' argument tuples with placeholders, and the refs."""
    seen: dict[int, int] = {}
    for _, args in jobs:
        for a in args:
            if not isinstance(a, (int, float, bool, str, type(None))):
                seen[id(a)] = seen.get(id(a), 0) + 1
    index: dict[int, int] = {}
    refs: list[Any] = []
    out = []
    for _, args in jobs:
        row = []
        for a in args:
            if seen.get(id(a), 0) > 1:
                if id(a) not in index:
                    index[id(a)] = len(refs)
                    refs.append(ray.put(a))
                row.append(_Shared(index[id(a)]))
            else:
                row.append(a)
        out.append(tuple(row))
    return out, refs


def run(
    spec: WorldSpec, jobs: list[tuple[Callable[..., Any], tuple[Any, ...]]], cfg: BackendConfig
) -> Iterator[Any]:
    """``fn(episode, *args)`` of every job, in order, on ``spec``'s actors."""
    if not jobs:
        return
    actors = actors_for(spec, cfg)
    rows, refs = _share(jobs)
    work = [(fn, row) for (fn, _), row in zip(jobs, rows, strict=True)]
    pool = ActorPool(actors)
    yield from pool.map(lambda actor, job: actor.call.remote(job[0], job[1], *refs), work)


def map_plain(fn: Callable[[Any], Any], items: list[Any], cfg: BackendConfig) -> list[Any]:
    """``fn(item)`` for every item, in order: on the simulator actors if there are any, else as
    Ray tasks of one CPU each."""
    ensure_init(cfg)
    actors = [a for group in _actors.values() for a in group]
    if actors:
        return list(ActorPool(actors).map(lambda actor, x: actor.plain.remote(fn, x), items))
    task = ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(fn)
    return list(ray.get([task.remote(x) for x in items]))


def shutdown() -> None:
    """Drop the actors and disconnect (tests; a process that exits does this anyway)."""
    _actors.clear()
    if ray.is_initialized():
        ray.shutdown()
