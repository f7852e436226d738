"""What every command-line program of the product shares: a parser whose errors are one line on
stderr and exit status 2, argument types that refuse non-finite and out-of-range numbers and
missing paths with a message naming the option, and ``run_main`` which turns the programs' own
errors into one line and status 1 instead of a traceback.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from onboard.robot.stall import StallRule

EXIT_ERROR, EXIT_USAGE = 1, 2
# set to 1: every program stops, with status 0, right after its arguments parsed (the README test
# runs each documented command this far: tests/test_readme.py)
PARSE_ONLY_ENV = "SUPERBALL_PARSE_ONLY"
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def version() -> str:
    """The installed package's version (``pyproject.toml``), or "unknown" when run from a
    checkout that was never installed."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as _version

    try:
        return _version("superball")
    except PackageNotFoundError:
        return "unknown"


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors are a single line: ``prog: error: ...``,
    with ``--version`` on every program (and on none of its subcommand parsers)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if not kwargs.get("add_help", True) or "parents" in kwargs:
            return
        self.add_argument("--version", action="version", version=f"{self.prog} {version()}")

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")

    def parse_args(self, args: Any = None, namespace: Any = None) -> Any:
        ns = super().parse_args(args, namespace)
        if os.environ.get(PARSE_ONLY_ENV) == "1":
            self.exit(0, f"{self.prog}: arguments parsed ({PARSE_ONLY_ENV}=1)\n")
        return ns


class UsageError(Exception):
    """A bad argument found after parsing (a file that does not load, ...): one line, exit 2."""


def number(
    lo: float = -math.inf,
    hi: float = math.inf,
    *,
    lo_open: bool = False,
    integer: bool = False,
) -> Callable[[str], float]:
    """An argparse type: a finite number in [lo, hi] (``lo_open``: lo excluded)."""

    def parse(text: str) -> float:
        try:
            v: float = int(text) if integer else float(text)
        except ValueError:
            kind = "a whole number" if integer else "a number"
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
        if v < lo or (lo_open and v == lo) or v > hi:
            left = "(" if lo_open else "["
            raise argparse.ArgumentTypeError(f"must be in {left}{lo:g}, {hi:g}], got {text!r}")
        return v

    parse.__name__ = "integer" if integer else "number"  # argparse names the type in errors
    return parse


def integer(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse type: a whole number in [lo, hi]."""
    f = number(lo, hi, integer=True)
    return lambda text: int(f(text))


POSITIVE = integer(1, 1_000_000)  # a count: trials, workers, rollouts


SECONDS_MAX = 1e6  # about 11 days: longer runs are a typo
seconds = number(0.0, SECONDS_MAX, lo_open=True)  # a positive duration


def existing_file(text: str) -> Path:
    p = Path(text)
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return p


def existing_dir(text: str) -> Path:
    p = Path(text)
    if not p.is_dir():
        raise argparse.ArgumentTypeError(f"no such directory: {text}")
    return p


def output_dir(text: str) -> Path:
    """An ``--out`` folder: created if missing (with its parents), and writable; else one line
    naming it (before a long job starts, not a traceback at its end)."""
    p = Path(text)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise argparse.ArgumentTypeError(
            f"cannot write to output folder {text}: {err.strerror or err}"
        ) from None
    return p


def output_file(text: str) -> Path:
    """A file to write at the end of a job (``--out calibration.toml``): its folder created if
    missing and writable, checked when the arguments are parsed (not after the technician has
    answered every question); an existing folder of that name is refused."""
    p = Path(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder; name a file in it")
    output_dir(str(p.parent) if str(p.parent) else ".")
    return p


def bundle_dir(text: str) -> Path:
    """A ``--bundle`` argument: a directory, or the name of a shipped bundle
    (``onboard.bundle.resolve_bundle``); a directory without a manifest is refused here, before
    a long job starts."""
    from onboard.bundle import MANIFEST, resolve_bundle, shipped_models_dirs

    p = resolve_bundle(text)
    if not p.is_dir():
        where = ", ".join(str(d) for d in shipped_models_dirs())
        raise argparse.ArgumentTypeError(
            f"no such bundle directory: {text} (also looked in {where})"
        )
    if not (p / MANIFEST).is_file():
        raise argparse.ArgumentTypeError(f"{text} is no bundle: it has no {MANIFEST}")
    return p


def policy_file(text: str) -> Path:
    """A ``--policy`` argument: an ONNX policy whose input is an observation layout
    (``onboard.bundle.policy_layout``), checked here rather than in the workers."""
    from onboard.bundle import policy_layout

    p = existing_file(text)
    try:
        policy_layout(p.read_bytes())
    except (OSError, ValueError) as err:
        raise argparse.ArgumentTypeError(f"{text}: {err}") from None
    return p


T = TypeVar("T")


def reasoned(parse: Callable[[str], T]) -> Callable[[str], T]:
    """An argparse type from a parser that raises ``ValueError``: its message is the one-line
    usage error (argparse alone would say only "invalid value")."""

    def convert(text: str) -> T:
        try:
            return parse(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    convert.__name__ = getattr(parse, "__name__", "value")
    return convert


# argparse type: ``AFTER_S,KICK_S,ANGLE_DEG``, a ``onboard.robot.stall.StallRule``
stall_rule = reasoned(StallRule.parse)


def add_stall_kick(p: argparse.ArgumentParser, before: str, after: str = "") -> None:
    """``--stall-kick AFTER,KICK,ANGLE`` (``stall_rule``), its help between ``before`` and
    ``after``."""
    p.add_argument(
        "--stall-kick",
        type=stall_rule,
        default=None,
        metavar="AFTER,KICK,ANGLE",
        help=f"{before} stall recovery above the policy: when the bottom face has not changed "
        "for AFTER s, turn the commanded direction by ANGLE degrees for KICK s, the other way "
        "each time (onboard.robot.stall, docs/onboard.md; not the paper's controller; "
        f"default: none){after}",
    )


def log_level(text: str) -> str:
    if text.upper() not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(f"must be one of {', '.join(LOG_LEVELS)}, got {text!r}")
    return text.upper()


def run_main(
    prog: str, body: Callable[[], int], errors: tuple[type[BaseException], ...] = ()
) -> int:
    """Run a program's body: ``UsageError`` -> one line, status 2; ``errors`` (the program's own
    failures: a file that does not load, ...) -> one line, status 1; Ctrl-C -> status 130."""
    try:
        return body()
    except UsageError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except errors as err:
        print(f"{prog}: error: {one_line(err)}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


class Progress:
    """Progress of a command that runs over ~10 s, on stderr (stdout keeps the result lines): on
    a terminal one line redrawn at most 5 times a second, elsewhere (a log, CI) a line at every
    tenth of the way; ``stage`` says what starts next. Off with ``enabled=False``. No tqdm: the
    simulator's commands have none (it comes with the toolchain)."""

    def __init__(
        self, what: str, total: float, unit: str = "", enabled: bool = True, stream: Any = None
    ) -> None:
        import sys
        import time

        self.what, self.total, self.unit, self.enabled = what, float(total), unit, enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._clock = time.monotonic
        self._t0 = self._clock()
        self._last = float("-inf")  # the first update is drawn at once
        self._tenth = -1

    def _write(self, text: str, end: str) -> None:
        self.stream.write(("\r" + text + "\x1b[K" if self.tty else text) + end)
        self.stream.flush()

    def update(self, done: float) -> None:
        if not self.enabled or self.total <= 0:
            return
        frac = min(1.0, max(0.0, done / self.total))
        now = self._clock()
        d = 0 if self.total >= 20 else 1  # decimals: 0.4/1.0 s, 12/100 s
        line = (
            f"{self.what}: {done:.{d}f}/{self.total:.{d}f}{self.unit} ({100 * frac:.0f} %, "
            f"{now - self._t0:.0f} s)"
        )
        if self.tty:
            if now - self._last >= 0.2 or frac >= 1.0:
                self._last = now
                self._write(line, "")
        elif int(10 * frac) > self._tenth:
            self._tenth = int(10 * frac)
            self._write(line, "\n")

    def stage(self, text: str) -> None:
        """A new phase of the job: its own line."""
        if self.enabled:
            self._write(f"{self.what}: {text}", "\n")

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
