"""What made a result, recorded beside it (``docs/results.md``): the code's git commit and
whether the tree had uncommitted changes, the versions of the libraries that change numbers, and
whatever the caller adds (the seed base, a fingerprint of what the trials depend on).

Written into every new evaluation's ``results.json``, every training iteration's
``metrics.jsonl`` record and every bundle manifest, so a change that alters a committed result
can be seen without re-running it. Pure standard library (the bundle writer is in ``onboard``).
"""

from __future__ import annotations

import platform
import subprocess
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any

# the libraries whose versions change simulated or trained numbers
NUMERIC_LIBRARIES = ("numpy", "dartpy", "torch", "onnxruntime", "scikit-learn", "numba")
ROOT = Path(__file__).resolve().parents[1]


@cache
def git_state(root: Path = ROOT) -> tuple[str | None, bool | None]:
    """(commit, dirty) of the checkout the code runs from; (None, None) outside one (a wheel).
    Dirty: a tracked file outside ``results/`` differs from the commit (untracked files are not
    counted). The store is left out: a result written into it (``results regenerate`` writes one
    row after another) is not a change to the code that makes the next, and what a result reads
    from the store (a policy, a bundle) is in its own fingerprint (``toolchain.fingerprint``)."""
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--",
             ".", ":(exclude)results"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None, None
    return commit or None, bool(status.strip())


@cache
def library_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in NUMERIC_LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def software_version() -> str | None:
    try:
        return metadata.version("superball")
    except metadata.PackageNotFoundError:
        return None


def provenance(**extra: Any) -> dict[str, Any]:
    """The record: ``commit``, ``dirty``, ``version`` (the installed package's), ``python``,
    ``libraries`` and the caller's ``extra`` keys."""
    commit, dirty = git_state()
    return {
        "commit": commit,
        "dirty": dirty,
        "version": software_version(),
        "python": platform.python_version(),
        "libraries": library_versions(),
        **extra,
    }
