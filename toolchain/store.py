"""The results store (``docs/results.md``): the one owner of where ``results/`` keeps things, of
the names that configs and commands use for them, and of the compact per-trial files.

Nothing outside this module spells a path into ``results/``. A config or a command names

* a training run by its id: ``run:ID`` (its ``checkpoint.pt``, the latest network) or
  ``run:ID@N`` (iteration N's ``policy-NNN.onnx``); ``--run ID`` on the command line;
* a QuickStep search's shape by its name: ``quickstep:NAME``; ``--quickstep NAME``;
* a shipped bundle by its registry name (``onboard.registry``); ``--bundle NAME``.

A plain path still works everywhere (a user's own files), and is taken as it is.

An evaluation's folder holds ``results.json`` (the summary and each trial's scalars and waypoint
lists), ``tracks.npz`` (each trial's ground track, millimetres as int32, compressed), ``table.md``
and ``tracks.png``. Evaluations written before ``tracks.npz`` keep the track in
``results.json``'s ``per_trial[i]["track_xy"]``; ``read_tracks`` reads both."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results"  # a checkout's store; an installed wheel has none
TRAIN = "train"
QUICKSTEP = "quickstep"
RESULTS_JSON = "results.json"
TRACKS = "tracks.npz"
REPLACED = "replaced-inputs.toml"  # rows whose inputs were overwritten after they were written
TRACK_UNIT_M = 1e-3  # tracks.npz holds millimetres

_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
_RUN_REF = re.compile(r"run:(?P<id>[^@]+)(?:@(?P<it>\d+))?")


class StoreError(ValueError):
    """A name that the store does not hold (the message says what was looked for)."""


def _checked_id(kind: str, name: str) -> str:
    if not _ID.fullmatch(name):
        raise StoreError(f"{kind} id {name!r}: use letters, digits, '.', '_' and '-'")
    return name


def run_dir(run_id: str, results: Path = RESULTS) -> Path:
    """The folder of training run ``run_id``."""
    return results / TRAIN / _checked_id("run", run_id)


_TRAINED_AS = re.compile(r"toolchain train .*--out (?:\S*/)?runs/(?P<name>[A-Za-z0-9_.-]+)")


def trained_as(results: Path = RESULTS) -> dict[str, str]:
    """The store's runs by the ``runs/NAME`` folder they were trained into: the training command in
    each committed ``config.toml``'s header. A run was sometimes committed under another name
    (``runs/p3-fast`` is ``gps-flat-normal-v2``); old commands name the folder it was trained in."""
    out: dict[str, str] = {}
    for cfg in sorted((results / TRAIN).glob("*/config.toml")):
        for line in cfg.read_text().splitlines()[:12]:
            m = _TRAINED_AS.search(line) if line.startswith("#") else None
            if m:
                out.setdefault(m["name"], cfg.parent.name)
                break
    return out


def replaced_inputs(results: Path = RESULTS) -> dict[str, str]:
    """The rows (id -> why) whose command still runs but not on the inputs that made them: a run
    trained further into the same folder after the row was written, its earlier policy never
    committed (``results/replaced-inputs.toml``). Re-running one would evaluate the later
    policy under the earlier row's name, so the check reports it as cannot-run with the why."""
    import tomllib

    path = results / REPLACED
    if not path.is_file():
        return {}
    return {str(k): str(v["why"]) for k, v in tomllib.loads(path.read_text()).items()}


def quickstep_file(name: str, results: Path = RESULTS) -> Path:
    """The JSON of QuickStep search ``name``."""
    return results / QUICKSTEP / f"{_checked_id('quickstep', name)}.json"


def evaluation_file(ref: str, results: Path = RESULTS) -> Path:
    """An evaluation's ``results.json``: ``ref`` itself if it is a file, else the one of index
    id ``ref`` (its folder under the store, e.g. ``eval/gps-flat-normal-p2``)."""
    p = Path(ref)
    if p.is_file() or p.is_absolute() or ".." in p.parts:
        return p
    return results / p / RESULTS_JSON


def resolve(ref: str, results: Path = RESULTS) -> Path:
    """The file a config's ``init_checkpoint`` / ``init_quickstep`` names: ``run:ID``,
    ``run:ID@N``, ``quickstep:NAME``, or a plain path (returned as it is)."""
    from toolchain.runs import CHECKPOINT, policy_name

    if ref.startswith("run:"):
        m = _RUN_REF.fullmatch(ref)
        if m is None:
            raise StoreError(f"{ref!r}: write run:ID or run:ID@ITERATION")
        run = run_dir(m["id"], results)
        path = run / (CHECKPOINT if m["it"] is None else policy_name(int(m["it"])))
    elif ref.startswith("quickstep:"):
        path = quickstep_file(ref.split(":", 1)[1], results)
    else:
        return Path(ref)
    if not path.is_file():
        raise StoreError(f"{ref!r}: {path} does not exist")
    return path


def cli_path(value: str, kind: str, results: Path = RESULTS) -> Path:
    """``--run``/``--quickstep`` on the command line: an existing path, else a run id / search
    name from the store (``run_dir`` / ``quickstep_file``)."""
    p = Path(value)
    if p.exists() or len(p.parts) > 1 or not _ID.fullmatch(value):
        return p
    named = run_dir(value, results) if kind == "run" else quickstep_file(value, results)
    return named if named.exists() else p


def write_tracks(out: Path, seeds: list[int], tracks: list[Any]) -> None:
    """Each trial's ground track (``TrialResult.track_xy``) into ``out/tracks.npz``."""
    arrs = [np.asarray(t, dtype=float).reshape(-1, 2) for t in tracks]
    xy = np.concatenate(arrs) if arrs else np.zeros((0, 2))
    np.savez_compressed(
        out / TRACKS,
        seeds=np.asarray(seeds, dtype=np.int64),
        lengths=np.asarray([len(a) for a in arrs], dtype=np.int32),
        xy_mm=np.round(xy / TRACK_UNIT_M).astype(np.int32),
    )


def read_tracks(folder: Path, doc: dict[str, Any] | None = None) -> list[np.ndarray]:
    """The ground tracks (metres, one ``(points, 2)`` array per trial) of an evaluation folder:
    from ``tracks.npz``, or from ``results.json`` for evaluations written before it."""
    if (folder / TRACKS).is_file():
        with np.load(folder / TRACKS) as z:
            xy = z["xy_mm"].astype(float) * TRACK_UNIT_M
            return np.split(xy, np.cumsum(z["lengths"])[:-1]) if len(z["lengths"]) else []
    doc = doc if doc is not None else json.loads((folder / RESULTS_JSON).read_text())
    return [np.asarray(t.get("track_xy", []), dtype=float).reshape(-1, 2) for t in doc["per_trial"]]
