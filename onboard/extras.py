"""The optional parts of the package and what each needs (``pyproject.toml``'s extras): the
robot computer installs the onboard service alone; the simulator (``sim``) and the training
toolchain (``toolchain``) come with their extras. A command of a part whose extra is not
installed says so in one line, with the install command, instead of a ``ModuleNotFoundError``
traceback from deep inside an import."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Callable
from types import TracebackType
from typing import Any

EXTRAS: dict[str, tuple[str, ...]] = {
    "sim": ("dartpy", "numba"),
    "toolchain": ("torch", "sklearn", "skl2onnx", "onnx", "matplotlib", "tqdm"),
    "telemetry": ("foxglove",),  # MCAP and the live Foxglove server (onboard.mcap_export)
}


class MissingExtraError(ModuleNotFoundError):
    """A part of the package was imported without the extra it needs."""


def missing(modules: tuple[str, ...]) -> list[str]:
    """The modules of ``modules`` that cannot be imported here (found without importing them)."""
    out = []
    for name in modules:
        try:
            if importlib.util.find_spec(name) is None:
                out.append(name)
        except (ImportError, ValueError):
            out.append(name)
    return out


def require(*extras: str, what: str) -> None:
    """Raise ``MissingExtraError`` naming the extras to install if a module of one is missing;
    an uncaught one (a command) is printed as its one line (``_excepthook``)."""
    gone = [m for e in extras for m in missing(EXTRAS[e])]
    if not gone:
        return
    spec = ",".join(extras)
    noun = "extras" if len(extras) > 1 else "extra"
    global _previous_hook
    if _previous_hook is None:
        _previous_hook = sys.excepthook
        sys.excepthook = _excepthook
    raise MissingExtraError(
        f"{what} needs the package's {spec} {noun}, not installed here (missing: "
        f'{", ".join(gone)}): in a checkout pip install -e ".[{spec}]" (make setup installs '
        f'every extra), from the release wheel pip install "superball-VERSION-py3-none-any.whl'
        f'[{spec}]" (docs/deploy.md; there is no superball on PyPI)',
        name=gone[0],
    )


_previous_hook: Callable[[type[BaseException], BaseException, TracebackType | None], Any] | None = (
    None
)


def _excepthook(kind: type[BaseException], err: BaseException, tb: TracebackType | None) -> None:
    if isinstance(err, MissingExtraError):
        print(f"error: {err}", file=sys.stderr)
    elif _previous_hook is not None:
        _previous_hook(kind, err, tb)
