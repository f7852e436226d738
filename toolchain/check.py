"""``toolchain results check`` (``docs/results.md``): do committed evaluations still hold?

For each row it re-runs the first few trials of the row's own ``toolchain eval`` command on the
row's seeds with today's code and compares them trial for trial with the committed ones:

* ``reproduced``: every re-run trial has the committed hits and misses and its forward speed
  within ``SPEED_TOLERANCE_CM_S``;
* ``stale``: some trial differs (the note says which and how, and which part of the trials'
  fingerprint changed where the row has one);
* ``cannot-run``: the command no longer runs (a file it names is gone, an option was renamed).

``--seconds S`` (the quick check) runs the trials for S seconds only and compares their ground
tracks with the committed tracks' first S seconds, to ``TRACK_TOLERANCE_M``. ``--bundle NAME``
runs the row's trials with the registry bundle instead of the row's own controller.

Each outcome is appended to ``results/checks.jsonl`` with the date, the commit and the sha256 of
the ``results.json`` it checked; ``toolchain.index`` takes the row's status from it."""

from __future__ import annotations

import contextlib
import datetime
import io
import json
import shlex
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard.provenance import provenance
from toolchain.index import CHECKS, file_sha
from toolchain.store import (
    QUICKSTEP,
    RESULTS,
    RESULTS_JSON,
    ROOT,
    TRAIN,
    read_tracks,
    replaced_inputs,
    trained_as,
)

# the toolchain's command line (toolchain.cli.main), passed in: the CLI runs this module, so this
# module does not import it
Runner = Callable[[list[str]], int]
SPEED_TOLERANCE_CM_S = 0.01
TRACK_TOLERANCE_M = 0.002  # tracks.npz rounds to the millimetre
DEFAULT_TRIALS = 2
# options naming the controller (dropped with --bundle) and options the check sets itself
CONTROLLER_OPTS = {"--bundle", "--quickstep", "--run", "--policy", "--iteration", "--average",
                   "--ensemble", "--stall-kick"}  # fmt: skip
OWN_OPTS = {"--trials", "--out", "--seed-base", "--seconds", "--workers"}
FLAG_OPTS = {"--no-progress", "--constant-heading", "--onboard-sensing"}  # options without a value
PATH_OPTS = {"--bundle", "--quickstep", "--run", "--policy"}


@dataclass
class Outcome:
    id: str
    status: str  # reproduced | stale | cannot-run
    note: str
    trials: int
    seconds: float
    date: str = ""
    wall_s: float = 0.0
    results_sha256: str = ""
    bundle: str | None = None
    argv: list[str] = field(default_factory=list)
    provenance: dict[str, Any] = field(default_factory=dict)


class CannotRun(Exception):
    pass


def eval_argv(command: str) -> list[str]:
    """The arguments after ``toolchain eval`` of a stored command line."""
    try:
        argv = shlex.split(command)
    except ValueError as err:
        raise CannotRun(f"its command does not parse: {err}") from err
    for i in range(len(argv) - 1):
        if argv[i].endswith("toolchain") and argv[i + 1] == "eval":
            return argv[i + 2 :]
    raise CannotRun("its command is not a `toolchain eval` command")


def _pairs(argv: list[str]) -> list[tuple[str, str | None]]:
    out: list[tuple[str, str | None]] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if "=" in a and a.startswith("--"):
            k, v = a.split("=", 1)
            out.append((k, v))
        elif a in FLAG_OPTS or i + 1 >= len(argv) or argv[i + 1].startswith("--"):
            out.append((a, None))
        else:
            # a value recorded without quotes (an old `--name` with spaces) runs to the next option
            j = i + 1
            while j + 1 < len(argv) and not argv[j + 1].startswith("--"):
                j += 1
            out.append((a, " ".join(argv[i + 1 : j + 1])))
            i = j
        i += 1
    return out


def _located(path: str, notes: list[str]) -> str:
    """A path from a stored command, found again: itself, the same path relative to the checkout
    (commands recorded with absolute paths), or an uncommitted ``runs/ID`` as the store's run."""
    p = Path(path)
    if p.exists() or (ROOT / p).exists():
        return path
    parts = p.parts
    for k in range(len(parts)):
        tail = Path(*parts[k:])
        if (ROOT / tail).exists() and k > 0:
            notes.append(f"{path} read as {tail}")
            return str(tail)
    if len(parts) >= 2 and parts[-2] == "runs":
        run = trained_as().get(parts[-1])
        if run is not None and (RESULTS / TRAIN / run).is_dir():
            notes.append(f"{path} read as the store's run {run}")
            return run
    return path


def _store_name(option: str, path: str) -> str:
    """A ``--run`` or ``--quickstep`` path into the store as the name commands use for it (the run
    id, the search's name: ``toolchain.store.cli_path``), so that a command run again records no
    path into ``results/`` (nor the machine's checkout); other paths unchanged."""
    p = Path(path)
    full = (p if p.is_absolute() else ROOT / p).resolve()
    if option == "--run" and full.parent == (RESULTS / TRAIN).resolve() and full.is_dir():
        return full.name
    if option == "--quickstep" and full.parent == (RESULTS / QUICKSTEP).resolve():
        return full.stem if full.suffix == ".json" and full.is_file() else path
    return path


def rerun_argv(
    command: str, seeds: list[int], trials: int, seconds: float, out: Path, bundle: str | None,
    notes: list[str],
) -> list[str]:  # fmt: skip
    argv = ["eval"]
    for k, v in _pairs(eval_argv(command)):
        if k in OWN_OPTS or k == "--no-progress" or (bundle and k in CONTROLLER_OPTS):
            continue
        if k in PATH_OPTS and v is not None:
            v = _store_name(k, _located(v, notes))
        argv += [k] if v is None else [k, v]
    if bundle:
        argv += ["--bundle", bundle]
    return argv + ["--seed-base", str(seeds[0]), "--trials", str(trials), "--seconds",
                   f"{seconds:g}", "--no-progress", "--out", str(out)]  # fmt: skip


def compare_trials(
    old: list[dict[str, Any]], new: list[dict[str, Any]], full: bool,
    old_tracks: list[np.ndarray], new_tracks: list[np.ndarray],
) -> list[str]:  # fmt: skip
    """What differs, trial by trial (empty: the same trials)."""
    diffs = []
    for i, (a, b) in enumerate(zip(old, new, strict=False)):
        if a["seed"] != b["seed"]:
            diffs.append(f"trial {i}: seed {a['seed']} against {b['seed']}")
        elif full:
            if (a["hits"], a["misses"]) != (b["hits"], b["misses"]):
                diffs.append(
                    f"seed {a['seed']}: hits {a['hits']}→{b['hits']}, "
                    f"misses {a['misses']}→{b['misses']}"
                )
            elif abs(a["forward_cm_s"] - b["forward_cm_s"]) > SPEED_TOLERANCE_CM_S:
                diffs.append(
                    f"seed {a['seed']}: forward {a['forward_cm_s']:.3f}→{b['forward_cm_s']:.3f} cm/s"
                )
        else:
            ta, tb = old_tracks[i], new_tracks[i]
            n = min(len(ta), len(tb))
            gap = float(np.max(np.abs(ta[:n] - tb[:n]))) if n else float("inf")
            if gap > TRACK_TOLERANCE_M:
                first = int(np.argmax(np.max(np.abs(ta[:n] - tb[:n]), axis=1) > TRACK_TOLERANCE_M))
                diffs.append(f"seed {a['seed']}: track {gap:.3f} m apart, from point {first}")
    if len(new) < len(old):
        diffs.append(f"{len(old) - len(new)} trials did not finish")
    return diffs


def _fingerprint_note(old: dict[str, Any], new: dict[str, Any]) -> str:
    fa = (old.get("provenance") or {}).get("fingerprint")
    fb = (new.get("provenance") or {}).get("fingerprint")
    if not fa or not fb:
        return ""
    changed = [k for k in fa if fa.get(k) != fb.get(k)]
    return f"; fingerprint changed: {', '.join(changed)}" if changed else "; same fingerprint"


def check(
    id_: str, trials: int = DEFAULT_TRIALS, seconds: float | None = None,
    bundle: str | None = None, results: Path = RESULTS, workers: int | None = None, *,
    run: Runner,
) -> Outcome:  # fmt: skip
    """Re-run the first ``trials`` trials of evaluation ``id_`` and compare (module docstring);
    ``run``: the toolchain's command line (``toolchain.cli.main``), which runs the row's
    command."""
    folder = results / id_
    doc = json.loads((folder / RESULTS_JSON).read_text())
    full = seconds is None or seconds >= float(doc["seconds"])
    secs = float(doc["seconds"]) if full else float(seconds or 0)
    n = min(trials, len(doc["per_trial"]))
    out = Outcome(id_, "cannot-run", "", n, secs, bundle=bundle)
    out.date = datetime.datetime.now(datetime.UTC).date().isoformat()
    out.results_sha256 = file_sha(folder / RESULTS_JSON)
    out.provenance = provenance()
    notes: list[str] = []
    t0 = time.perf_counter()
    replaced = replaced_inputs(results).get(id_)
    if replaced is not None:  # it would run, on another policy than the one it measured
        out.note = f"its inputs were replaced after it was written: {replaced}"
        return _done(out, notes, t0)
    buf = io.StringIO()  # what the re-run printed: the reason when it cannot run
    with tempfile.TemporaryDirectory(prefix="check-") as tmp:
        try:
            argv = rerun_argv(doc["command"], doc["seeds"], n, secs, Path(tmp), bundle, notes)
            if workers is not None:
                argv += ["--workers", str(workers)]
            out.argv = argv
            with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
                rc = run(argv)
            if rc != 0:
                raise CannotRun(f"exit {rc}: {buf.getvalue().strip().splitlines()[-1:]}")
            new = json.loads((Path(tmp) / RESULTS_JSON).read_text())
            if new["trials"] < new["trials_asked"]:  # Ctrl-C reached the trials: not a finding
                raise KeyboardInterrupt
        except CannotRun as err:
            out.note = str(err)
            return _done(out, notes, t0)
        except SystemExit as err:  # argparse: an option or a file the command names is gone
            lines = buf.getvalue().strip().splitlines()
            out.note = f"exit {err.code}: {lines[-1] if lines else ''}"
            return _done(out, notes, t0)
        except Exception as err:  # noqa: BLE001 - any failure of an old command is a finding
            out.note = f"{type(err).__name__}: {err}"
            return _done(out, notes, t0)
        diffs = compare_trials(
            doc["per_trial"][:n], new["per_trial"], full,
            [] if full else read_tracks(folder, doc)[:n], [] if full else read_tracks(Path(tmp)),
        )  # fmt: skip
    out.status = "stale" if diffs else "reproduced"
    what = f"{n} trials × {secs:g} s" + ("" if full else " (tracks)")
    out.note = (
        f"{what}: "
        + ("; ".join(diffs[:3]) + (f"; {len(diffs) - 3} more" if len(diffs) > 3 else ""))
        if diffs
        else f"{what} the same"
    ) + _fingerprint_note(doc, new)
    return _done(out, notes, t0)


def regenerate(
    id_: str, results: Path = RESULTS, workers: int | None = None, *, run: Runner
) -> int:
    """Run evaluation ``id_``'s own command again, all its trials, into its own folder (the old
    files stay in git's history) with ``run`` (``toolchain.cli.main``); the command's exit
    code."""
    folder = results / id_
    doc = json.loads((folder / RESULTS_JSON).read_text())
    notes: list[str] = []
    # The command it records names its folder as a user would type it, from the checkout.
    out = folder.relative_to(Path.cwd()) if folder.is_relative_to(Path.cwd()) else folder
    argv = rerun_argv(doc["command"], doc["seeds"], int(doc.get("trials_asked", doc["trials"])), float(doc["seconds"]),
                      out, None, notes)  # fmt: skip
    if workers is not None:
        argv += ["--workers", str(workers)]
    return run(argv)


def _done(out: Outcome, notes: list[str], t0: float) -> Outcome:
    if notes:
        out.note += " (" + "; ".join(notes) + ")"
    out.wall_s = round(time.perf_counter() - t0, 1)
    return out


def record(outcome: Outcome, results: Path = RESULTS) -> None:
    with open(results / CHECKS, "a") as fh:
        fh.write(json.dumps(asdict(outcome)) + "\n")
