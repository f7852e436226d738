"""Questions to the technician: a default, a parser that re-asks on bad answers, and a
non-interactive mode where the answers come from a file.

Every question has an id, printed with it (``(id spool.p0.r0.m07)``), so an answers file, a
script or the simulated technician can answer it. Answers files are TOML or JSON mapping ids to
answers; a question the file does not answer stops the run with a message naming the id.
"""

from __future__ import annotations

import json
import select
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO, TypeVar

from calibration.errors import AnswerError, NoAnswer

T = TypeVar("T")


def load_answers(path: str | Path) -> dict[str, Any]:
    text = Path(path).read_text()
    try:
        doc = json.loads(text) if str(path).endswith(".json") else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as err:
        raise NoAnswer(f"answers file {path}: cannot parse it ({err})") from err
    if not isinstance(doc, dict):
        raise NoAnswer(f"answers file {path}: expected a table of question id -> answer")
    return {str(k): v for k, v in doc.items()}


class Prompter:
    def __init__(
        self,
        answers: dict[str, Any] | None = None,
        stdin: TextIO | None = None,
        stdout: TextIO | None = None,
        max_tries: int = 20,
    ) -> None:
        self.answers = answers
        self.stdin = stdin or sys.stdin
        self.out = stdout or sys.stdout
        self.max_tries = max_tries

    def say(self, text: str = "") -> None:
        self.out.write(text + "\n")
        self.out.flush()

    def ask(self, qid: str, text: str, parse: Callable[[str], T], default: str | None = None) -> T:
        """Ask until ``parse`` accepts the answer (it raises ``AnswerError`` with the reason)."""
        shown = f"{text} [{default}]" if default is not None else text
        for _ in range(self.max_tries):
            if self.answers is not None:
                if qid not in self.answers and default is None:
                    raise NoAnswer(f"the answers file has no answer for {qid!r} ({text})")
                raw = str(self.answers.get(qid, default))
                self.say(f"{shown} (id {qid}): {raw}")
            else:
                self.out.write(f"{shown} (id {qid}): ")
                self.out.flush()
                line = _readline(self.stdin)
                if not line:
                    raise EOFError(f"input ended while asking {qid!r}")
                raw = line.strip() or (default or "")
            try:
                return parse(raw)
            except AnswerError as err:
                self.say(f"  ! {err}; please answer again")
                if self.answers is not None:
                    raise NoAnswer(f"answers file: {qid!r} = {raw!r} is not usable: {err}") from err
        raise AnswerError(f"no usable answer to {qid!r} after {self.max_tries} tries")

    def yes(self, qid: str, text: str, default: bool = True) -> bool:
        return self.ask(qid, text + " (y/n)", parse_yes, "y" if default else "n")


def _readline(stream: TextIO) -> str:
    """``stream.readline()``, waiting in short slices when the stream is a real file.

    Ctrl-C (SIGINT) may be delivered to any thread of the process -- the bus thread, a BLAS
    thread -- and then does not interrupt the main thread's blocking read, so a wizard waiting
    at a prompt would not stop. Waking every 0.2 s lets the main thread run Python's handler
    (KeyboardInterrupt) whichever thread took the signal."""
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError):  # StringIO and friends: nothing to wait for
        return stream.readline()
    while not select.select([fd], [], [], 0.2)[0]:
        pass
    return stream.readline()


def parse_yes(raw: str) -> bool:
    r = raw.strip().lower()
    if r in ("y", "yes", "j", "ja", "1", "true"):
        return True
    if r in ("n", "no", "nein", "0", "false"):
        return False
    raise AnswerError(f"{raw!r} is not yes or no")


def parse_number(lo: float, hi: float, unit: str) -> Callable[[str], float]:
    """A number within [lo, hi] (in ``unit``); anything else is re-asked with the reason."""

    def parse(raw: str) -> float:
        try:
            v = float(raw.replace(",", "."))
        except ValueError:
            raise AnswerError(f"{raw!r} is not a number") from None
        if v != v or not lo <= v <= hi:
            raise AnswerError(f"{raw} {unit} is outside the plausible {lo:g}-{hi:g} {unit}")
        return v

    return parse


def parse_text(raw: str) -> str:
    r = raw.strip()
    if not r or len(r) > 80 or any(c in r for c in '"\\\n'):
        raise AnswerError("give 1-80 characters without quotes or backslashes")
    return r
