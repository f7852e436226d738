"""Where the toolchain's embarrassingly parallel work runs (``docs/cluster.md``).

Two kinds, chosen by configuration only (the same command otherwise, the same results):

* ``local`` (the default): worker processes on this machine (``toolchain.pool``), no extra
  dependency;
* ``ray``: the same functions as Ray tasks on a Ray cluster (``toolchain.ray_backend``; the
  ``cluster`` extra, ``pip install '.[cluster]'``): rollouts and evaluation trials on simulator
  actors that build their Episode once and are reused, the C-step's LQG chunks as tasks.

The choice comes from ``python -m toolchain --backend ray --ray-address ADDRESS ...`` or from the
environment (``SUPERBALL_BACKEND``, ``SUPERBALL_RAY_ADDRESS``, ``SUPERBALL_RAY_WORKERS``), which
scripts that use ``toolchain.pool`` (``scripts/robustness.py``) follow too. Nothing here imports
Ray.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

KINDS = ("local", "ray")


@dataclass(frozen=True)
class BackendConfig:
    kind: str = "local"
    # ray: what ray.init(address=...) gets ("auto": the cluster this node belongs to,
    # "HOST:6379", "ray://HOST:10001"); "": a Ray instance started for this process alone
    address: str = ""
    # ray: simulator actors per world (default: the cluster's CPUs); local: see --workers
    workers: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"backend must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"backend workers must be >= 1, got {self.workers}")

    def describe(self) -> dict[str, object]:
        """What a run directory records (``backend.jsonl``)."""
        return {"backend": self.kind, "address": self.address, "workers": self.workers}


def from_env(env: dict[str, str] | None = None) -> BackendConfig:
    e = os.environ if env is None else env
    workers = e.get("SUPERBALL_RAY_WORKERS", "")
    try:
        n = int(workers) if workers else None
    except ValueError:
        raise ValueError(f"SUPERBALL_RAY_WORKERS must be an integer, got {workers!r}") from None
    return BackendConfig(
        kind=e.get("SUPERBALL_BACKEND", "local") or "local",
        address=e.get("SUPERBALL_RAY_ADDRESS", ""),
        workers=n,
    )


_current: BackendConfig | None = None


def configure(cfg: BackendConfig) -> None:
    """Use ``cfg`` from now on in this process (``toolchain.cli`` calls it once)."""
    global _current
    _current = cfg


def current() -> BackendConfig:
    """The configured backend, else the environment's."""
    return _current if _current is not None else from_env()
