"""A fingerprint of what an evaluation's trials depend on (``docs/results.md``): the simulator's
parameters, the terrain every trial runs on, and the first trial's start (the randomised reset)
and task (its waypoints), each as a short hash, and the controller (``controller_fingerprint``:
the bytes of every policy, bundle or QuickStep file it was built from). A change to the simulator,
the terrain field, the reset, the task generator or the policy changes it, so a committed result
that such a change made stale shows without re-running it (``onboard.provenance``)."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from sim.physics.worldspec import WorldSpec
from toolchain.controllers import ControllerSpec


def _h(*parts: bytes) -> str:
    d = hashlib.sha256()
    for p in parts:
        d.update(p)
    return d.hexdigest()[:16]


def _array(x: Any) -> bytes:
    return np.ascontiguousarray(np.round(np.asarray(x, dtype=np.float64), 9)).tobytes()


def trial_fingerprint(
    world: WorldSpec, seed: int, constant_heading: bool = False, heading_rad: float = 0.0
) -> dict[str, str]:
    """``{sim, terrain, start, task}`` for the trial ``seed`` of ``world`` (reset as
    ``toolchain.evaluate.run_trial`` resets it)."""
    ep = world.build()
    step = ep.reset(
        seed,
        heading_rad=heading_rad if constant_heading else None,
        constant_heading=constant_heading,
    )
    t = ep.terrain
    heights = b"" if t.heights_m is None else _array(t.heights_m)
    return {
        "sim": _h(repr(ep.cfg).encode()),
        "terrain": _h(
            t.kind.encode(), heights, _array(t.origin_m), _array([t.spacing_m, t.slope_deg])
        ),
        "start": _h(_array(step.truth.node_pos_m), _array(step.truth.rest_length_m)),
        "task": _h(_array(ep.tracker.points)),
    }


def _spec_bytes(x: Any) -> bytes:
    """A controller spec's ``as_tuple`` form as bytes, the files it names read:
    a folder (a bundle) as its files' names and contents, a file as its contents."""
    if isinstance(x, bytes):
        return hashlib.sha256(x).digest()
    if isinstance(x, (tuple, list)):
        return b"(" + b",".join(_spec_bytes(v) for v in x) + b")"
    if isinstance(x, dict):
        return _spec_bytes(sorted(x.items()))
    if isinstance(x, str) and x and Path(x).exists():
        p = Path(x)
        files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
        return b"".join(
            f.relative_to(p).as_posix().encode() + hashlib.sha256(f.read_bytes()).digest()
            if p.is_dir()
            else hashlib.sha256(f.read_bytes()).digest()
            for f in files
        )
    if isinstance(x, np.ndarray):
        return _array(x)
    return repr(x).encode()


def controller_fingerprint(spec: ControllerSpec) -> str:
    """A short hash of the controller a spec builds: a policy rewritten in place, a bundle whose
    classifier changed or a QuickStep search run again gives another. It hashes the spec's
    ``as_tuple`` form, the shape the committed results were fingerprinted with."""
    return _h(_spec_bytes(spec.as_tuple()))
