"""The results index (``results/index.tsv``, ``docs/results.md``): one row per evaluation in the
store, generated from the evaluations' own ``results.json`` and from the record of
``toolchain results check`` (``results/checks.jsonl``), never typed by hand.

A row's ``status``: ``reproduced`` (the check re-ran some of its trials and got the same ones),
``stale`` (the check got other trials: today's code no longer gives this row; regenerate it),
``cannot-run`` (its command no longer runs, the reason in ``note``) or ``unchecked``. A check
counts only for the ``results.json`` it checked (its sha256): a regenerated row is unchecked
again until checked."""

from __future__ import annotations

import csv
import hashlib
import json
import shlex
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from toolchain import seeds as seed_ranges
from toolchain.store import RESULTS, RESULTS_JSON

INDEX = "index.tsv"
CHECKS = "checks.jsonl"
STATUSES = ("reproduced", "stale", "cannot-run", "unchecked")


@dataclass(frozen=True)
class Row:
    id: str  # the folder under results/, e.g. eval/gps-flat-normal-p2
    controller: str
    train_test: str  # e.g. fast→normal
    terrain: str  # flat, rough 44°, rough 25°, ascent 25°, rough field ...
    task: str
    seeds: str  # e.g. standard 1000000+64
    trials: int
    seconds: float
    hits: float
    hits_sd: float
    misses: float
    forward_cm_s: float
    commit: str  # the code that made it ("" before results recorded it), "*" when dirty
    status: str
    checked: str  # the date of the check the status comes from
    note: str  # what the check found
    command: str

    @property
    def table(self) -> str:
        return f"{self.hits:.1f} ± {self.hits_sd:.1f}"


COLUMNS = [f.name for f in fields(Row)]


def _flag(argv: list[str], name: str) -> str | None:
    for i, a in enumerate(argv[:-1]):
        if a == name:
            return argv[i + 1]
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
    return None


def train_test(doc: dict[str, Any]) -> str:
    """``TRAIN→TEST`` of an evaluation: the command's ``--train-system`` (else ``?``) and the
    system it ran on."""
    try:
        argv = shlex.split(str(doc.get("command", "")))
    except ValueError:
        argv = []
    train = _flag(argv, "--train-system")
    return f"{(train or '?').lower()}→{str(doc.get('system', '?')).lower()}"


def terrain_label(doc: dict[str, Any]) -> str:
    t = str(doc.get("terrain", "flat"))
    if t == "rough":
        label = f"rough {doc.get('rough_slope_deg', 44.0):g}°"
        if doc.get("rough_field"):
            f = doc["rough_field"]
            label += " field " + ",".join(f"{v:g}" for v in f.values())
        return label
    if t == "ascent":
        return f"ascent {doc.get('slope_deg', '?')}°"
    return t


def seeds_label(seeds: list[int]) -> str:
    if not seeds:
        return ""
    kind = seed_ranges.kind_of(int(seeds[0])) or "other"
    return f"{kind} {seeds[0]}+{len(seeds)}"


def file_sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def is_evaluation(doc: object) -> bool:
    return isinstance(doc, dict) and {"summary", "per_trial", "command"} <= doc.keys()


def evaluations(results: Path = RESULTS) -> Iterator[tuple[str, Path, dict[str, Any]]]:
    """``(id, folder, results.json)`` of every evaluation in the store, in id order (the store's
    other ``results.json`` files, robustness sweeps and diagnostics, are not evaluations)."""
    for f in sorted(results.rglob(RESULTS_JSON)):
        try:
            doc = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        if is_evaluation(doc):
            yield f.parent.relative_to(results).as_posix(), f.parent, doc


def latest_checks(results: Path = RESULTS, bundles: bool = False) -> dict[str, dict[str, Any]]:
    """The last check record (``results/checks.jsonl``, one JSON object a line) of every row id,
    or with ``bundles`` of every registry bundle (``check --bundles``: a bundle's check is the
    registry's, not the row's)."""
    out: dict[str, dict[str, Any]] = {}
    p = results / CHECKS
    if p.is_file():
        for line in p.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                if (rec.get("bundle") is not None) == bundles:
                    out[rec["bundle"] if bundles else rec["id"]] = rec
    return out


def make_row(
    id_: str, folder: Path, doc: dict[str, Any], check: dict[str, Any] | None = None
) -> Row:
    s = doc["summary"]
    prov = doc.get("provenance") or {}
    commit = str(prov.get("commit") or "")[:10] + ("*" if prov.get("dirty") else "")
    status, checked, note = "unchecked", "", ""
    if check is not None and check.get("results_sha256") == file_sha(folder / RESULTS_JSON):
        status, checked, note = check["status"], check["date"], check.get("note", "")
    return Row(
        id=id_,
        controller=str(doc.get("controller", "")),
        train_test=train_test(doc),
        terrain=terrain_label(doc),
        task=str(doc.get("task", "")),
        seeds=seeds_label(list(doc.get("seeds", []))),
        trials=int(doc.get("trials", len(doc["per_trial"]))),
        seconds=float(doc.get("seconds", 0.0)),
        hits=round(float(s["hits"]["mean"]), 3),
        hits_sd=round(float(s["hits"]["std"]), 3),
        misses=round(float(s["misses"]["mean"]), 3),
        forward_cm_s=round(float(s.get("forward_cm_s", {}).get("mean", float("nan"))), 2),
        commit=commit,
        status=status,
        checked=checked,
        note=note,
        command=str(doc.get("command", "")),
    )


def build(results: Path = RESULTS) -> list[Row]:
    checks = latest_checks(results)
    return [make_row(i, f, d, checks.get(i)) for i, f, d in evaluations(results)]


def write(rows: Iterable[Row], results: Path = RESULTS) -> Path:
    path = results / INDEX
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, COLUMNS, delimiter="\t", lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow(
                {k: str(v).replace("\t", " ").replace("\n", " ") for k, v in asdict(r).items()}
            )
    return path


def read(results: Path = RESULTS) -> list[Row]:
    path = results / INDEX
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: run `python -m toolchain results index`")
    types = {f.name: f.type for f in fields(Row)}
    rows = []
    with open(path, newline="") as fh:
        for d in csv.DictReader(fh, delimiter="\t"):
            conv: dict[str, Any] = {
                k: int(v) if types[k] == "int" else float(v) if types[k] == "float" else v
                for k, v in d.items()
            }
            rows.append(Row(**conv))
    return rows


def select(
    rows: Iterable[Row],
    text: str | None = None,
    terrain: str | None = None,
    system: str | None = None,
    status: str | None = None,
    seeds: str | None = None,
) -> list[Row]:
    """The rows whose id or controller holds ``text`` (a row whose id is ``text`` exactly: that
    row alone), whose terrain starts with ``terrain``, whose test system is ``system``, with that
    ``status`` and seed range (``standard``, ...)."""
    rows = list(rows)
    if text and any(r.id == text for r in rows):
        rows = [r for r in rows if r.id == text]
    out = []
    for r in rows:
        if text and text.lower() not in (r.id + " " + r.controller).lower():
            continue
        if terrain and not r.terrain.startswith(terrain.lower()):
            continue
        if system and r.train_test.split("→")[-1] != system.lower():
            continue
        if status and r.status != status:
            continue
        if seeds and not r.seeds.startswith(seeds):
            continue
        out.append(r)
    return out


def format_table(rows: list[Row]) -> str:
    head = ["id", "controller", "train→test", "terrain", "seeds", "trials×s", "hits", "misses",
            "cm/s", "commit", "status"]  # fmt: skip
    body = [
        [r.id, r.controller[:40], r.train_test, r.terrain, r.seeds, f"{r.trials}×{r.seconds:g}",
         r.table, f"{r.misses:.1f}", f"{r.forward_cm_s:.1f}", r.commit or "-", r.status]
        for r in rows
    ]  # fmt: skip
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body, strict=False)]
    lines = ["  ".join(str(x).ljust(w) for x, w in zip(line, widths, strict=True)).rstrip()
             for line in [head, *body]]  # fmt: skip
    return "\n".join([lines[0], "  ".join("-" * w for w in widths), *lines[1:]])


def compare(a: str, b: str, results: Path = RESULTS) -> str:
    """Two evaluations side by side: their summaries and, on the seeds they share, the trials
    that differ (paired)."""
    docs = {}
    for id_ in (a, b):
        f = results / id_ / RESULTS_JSON
        if not f.is_file():
            raise FileNotFoundError(f"no evaluation {id_!r} ({f} does not exist)")
        docs[id_] = json.loads(f.read_text())
    da, db = docs[a], docs[b]
    lines = [f"{'':18}{a:>40}  {b:>40}"]
    for key in ("controller", "system", "terrain", "task", "trials", "seconds"):
        lines.append(f"{key:18}{str(da.get(key))[:40]:>40}  {str(db.get(key))[:40]:>40}")
    for key in ("hits", "misses", "forward_cm_s", "lateral_cm_s"):
        sa, sb = da["summary"].get(key), db["summary"].get(key)
        if sa and sb:
            xa, xb = f"{sa['mean']:.2f} ± {sa['std']:.2f}", f"{sb['mean']:.2f} ± {sb['std']:.2f}"
            lines.append(f"{key:18}{xa:>40}  {xb:>40}   Δ {sb['mean'] - sa['mean']:+.2f}")
    ta = {t["seed"]: t for t in da["per_trial"]}
    shared = [t for t in db["per_trial"] if t["seed"] in ta]
    if shared:
        same = [
            t
            for t in shared
            if (t["hits"], t["misses"]) == (ta[t["seed"]]["hits"], ta[t["seed"]]["misses"])
        ]
        dh = sum(t["hits"] - ta[t["seed"]]["hits"] for t in shared) / len(shared)
        lines.append(
            f"paired on {len(shared)} shared seeds: {len(same)} with the same hits and misses, "
            f"mean hit difference {dh:+.2f}"
        )
    else:
        lines.append("no shared seeds: not a paired comparison")
    return "\n".join(lines)
