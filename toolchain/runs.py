"""A training run's directory (``docs/training.md``): the one owner of its file names and of
picking a policy from it (an iteration's, the latest, the weight average of several, or their
output ensemble)."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path
from typing import Any

CONFIG = "config.toml"
CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.jsonl"
CURVE = "curve.png"
LATEST_POLICY = "policy.onnx"
BACKENDS = "backend.jsonl"  # one line per start or resume: where its iterations ran


class RunError(ValueError):
    """A run directory, iteration or average that cannot give a policy (the message says why)."""


def policy_name(iteration: int) -> str:
    """The file each iteration's policy is written to: ``policy-NNN.onnx``."""
    return f"policy-{iteration:03d}.onnx"


def iterations_with_policies(run: Path) -> list[int]:
    return sorted(int(p.stem.split("-")[1]) for p in run.glob("policy-[0-9][0-9][0-9].onnx"))


def run_config(run: Path) -> dict[str, Any]:
    if not (run / CONFIG).is_file():
        raise RunError(f"{run} is not a training run directory (no {CONFIG})")
    return tomllib.loads((run / CONFIG).read_text())


def run_policy(
    run: Path,
    iteration: int | None = None,
    average: int | None = None,
    ensemble: int | None = None,
) -> tuple[bytes, dict[str, Any]]:
    """A training run's latest policy ONNX (or iteration ``iteration``'s) and its config.
    ``average``: the weight average of that many iterations' policies, ending at ``iteration``
    (default: the last one; ``toolchain.export.average_policies``). ``ensemble``: the mean of
    that many iterations' policies' outputs, one graph (``toolchain.export.ensemble_policies``)."""
    cfg = run_config(run)
    if average is not None and ensemble is not None:
        raise RunError("give --average or --ensemble, not both")
    count = average if ensemble is None else ensemble
    if count is None:
        name = LATEST_POLICY if iteration is None else policy_name(iteration)
        if not (run / name).is_file():
            raise RunError(f"{run} has no {name}")
        return (run / name).read_bytes(), cfg
    from toolchain.export import average_policies, ensemble_policies

    flag = "--average" if ensemble is None else "--ensemble"
    try:
        blobs = _last_policies(run, count, iteration, flag)
    except RunError as err:
        kept = run / f"policy-average-{count}.onnx"
        if ensemble is not None or iteration is not None or not kept.is_file():
            raise
        # a run committed with the average an earlier evaluation wrote beside its policies
        # (policy-average-N.onnx, 2026-12-12..15) and not the iterations it was made of
        print(f"note: {err}; its committed {kept.name} used", file=sys.stderr)
        return kept.read_bytes(), cfg
    try:
        return (average_policies if ensemble is None else ensemble_policies)(blobs), cfg
    except ValueError as err:
        raise RunError(f"{run}: cannot combine its policies: {err}") from err


def _last_policies(run: Path, count: int, iteration: int | None, flag: str) -> list[bytes]:
    """The ONNX bytes of ``count`` consecutive iterations' policies ending at ``iteration``
    (default: the last one written)."""
    done = iterations_with_policies(run)
    last = done[-1] if done and iteration is None else iteration
    if last is None or count < 1:
        raise RunError(f"{run}: nothing to combine (iterations found: {len(done)})")
    wanted = list(range(last - count + 1, last + 1))
    missing = [i for i in wanted if i not in done]
    if missing:
        raise RunError(
            f"{run}: {flag} {count} ending at iteration {last} needs policy-NNN.onnx for "
            f"iterations {wanted[0]}..{last}; missing {missing[:5]}"
        )
    return [(run / policy_name(i)).read_bytes() for i in wanted]
