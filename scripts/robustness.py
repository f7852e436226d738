"""The robustness table (docs/robustness.md): the waypoint evaluation of each bundle
with each reality-gap perturbation (sim/physics/perturb.py) alone at each scale, plus an unperturbed row.

    python scripts/robustness.py --bundle models/quickstep-flat-normal \\
        --bundle models/gps-sync-flat-normal --trials 16 --seconds 60

Every trial is the one ``toolchain eval --bundle DIR --onboard-sensing --perturb NAME=SCALE``
runs (the same controller spec, ``toolchain.onboard_eval.OnboardSensing``, trial and
``toolchain.pool``), so a row can be checked with that command. ``--truth`` runs the bundles on the simulator's true state
instead. Writes ``table.md`` (rows: perturbation x scale; columns: per bundle, waypoint hits and
forward speed) and ``results.json`` (the command line, the nominal sizes, every row's summaries
and per-trial numbers) to ``--out``, rewritten after every row, so an interrupted run keeps the
rows it finished (``"complete": false``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from onboard import cli
from onboard.provenance import provenance
from toolchain.store import RESULTS

if TYPE_CHECKING:
    from toolchain.controllers import ControllerSpec

DEFAULT_OUT = RESULTS / "robustness"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    from sim.physics.params import SYSTEM_NAMES
    from sim.physics.perturb import Perturbation
    from sim.physics.terrain import TERRAINS

    names = Perturbation.names()
    p = cli.ArgumentParser(
        prog="python scripts/robustness.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--bundle", type=cli.bundle_dir, action="append", required=True, help="repeatable"
    )
    p.add_argument("--trials", type=cli.integer(1, 100_000), default=16, help="per cell")
    p.add_argument("--seconds", type=cli.seconds, default=60.0, help="per trial")
    p.add_argument(
        "--seed-base",
        type=cli.integer(0, 2**32 - 1),
        default=None,
        help="trial i resets with seed BASE + i (default: toolchain eval's 1,000,000)",
    )
    p.add_argument(
        "--scales",
        type=_scales,
        default=(1.0, 2.0),
        help="scales of each perturbation, comma-separated (default 1,2)",
    )
    p.add_argument(
        "--only",
        choices=names,
        action="append",
        default=None,
        metavar="NAME",
        help=f"only these perturbations (repeatable; default all: {', '.join(names)})",
    )
    p.add_argument(
        "--truth",
        action="store_true",
        help="the bundles on the simulator's true state instead of onboard sensing",
    )
    p.add_argument("--debounce", type=cli.integer(1, 50), default=3, help="onboard sensing")
    p.add_argument("--system", type=str.lower, choices=SYSTEM_NAMES, default="normal")
    p.add_argument("--terrain", choices=TERRAINS, default="flat")
    p.add_argument("--workers", type=cli.integer(1, 1024), default=None, help="default: per core")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def _scales(text: str) -> tuple[float, ...]:
    parse = cli.number(0.0, 1000.0, lo_open=True)
    out = tuple(parse(x) for x in text.split(",") if x.strip())
    if not out:
        raise argparse.ArgumentTypeError("give at least one scale")
    return out


def controller_spec(bundle: Path, truth: bool, debounce: int) -> ControllerSpec:
    """The controller ``toolchain eval --bundle B [--onboard-sensing --debounce N]`` runs."""
    from toolchain.controllers import BundlePolicy
    from toolchain.onboard_eval import OnboardSensing

    return BundlePolicy(str(bundle)) if truth else OnboardSensing(str(bundle), debounce)


def rows(names: tuple[str, ...], scales: tuple[float, ...]) -> list[tuple[str, float]]:
    return [("none", 0.0)] + [(n, s) for n in names for s in scales]


def _pm(s: dict[str, dict[str, float]], key: str) -> str:
    return f"{s[key]['mean']:.1f} ± {s[key]['std']:.1f}"


def heading(
    trials: int,
    seconds: float,
    system: str,
    terrain: str,
    truth: bool,
    debounce: int,
    seeds: list[int],
) -> str:
    """The table's first line (also for a merged table, from its runs' records)."""
    sensing = "true state" if truth else f"onboard sensing (debounce {debounce})"
    return (
        f"{trials} trials × {seconds:g} s per cell, {system}/{terrain}, waypoints, "
        f"{sensing}, seeds {seeds[0]}..{seeds[-1]}; each perturbation alone, scale 1 = its "
        "nominal size (docs/robustness.md); hits and forward speed: mean ± 1 sigma over trials"
    )


def table(head: str, bundles: list[str], done: list[dict[str, Any]], footer: str) -> str:
    cols = "".join(f" {b} hits | {b} forward (cm/s) |" for b in bundles)
    lines = [head, "", f"| perturbation | scale |{cols}", "|---|---|" + "---|---|" * len(bundles)]
    for row in done:
        cells = "".join(
            f" {_pm(row['summary'][b], 'hits')} | {_pm(row['summary'][b], 'forward_cm_s')} |"
            for b in bundles
        )
        lines.append(f"| {row['perturbation']} | {row['scale']:g} |{cells}")
    return "\n".join([*lines, "", footer]) + "\n"


def merge(dirs: list[Path], out: Path) -> int:
    """One table from several complete runs of this script over the same rows, trials and seeds
    (a bundle column added later without re-running the others)."""
    recs = [json.loads((d / "results.json").read_text()) for d in dirs]
    key = ("sensing", "debounce", "system", "terrain", "trials", "seconds", "seeds")
    for d, r in zip(dirs, recs, strict=True):
        if not r.get("complete"):
            raise SystemExit(f"robustness: {d} is not complete")
        if any(r[k] != recs[0][k] for k in key) or [
            (x["perturbation"], x["scale"]) for x in r["rows"]
        ] != [(x["perturbation"], x["scale"]) for x in recs[0]["rows"]]:
            raise SystemExit(f"robustness: {d} has other rows, trials or seeds than {dirs[0]}")
    bundles = [Path(b).name for r in recs for b in r["bundles"]]
    if len(set(bundles)) != len(bundles):
        raise SystemExit("robustness: a bundle appears in two of the merged runs")
    done = []
    for i, row in enumerate(recs[0]["rows"]):
        both = [r["rows"][i] for r in recs]
        done.append(
            {
                "perturbation": row["perturbation"],
                "scale": row["scale"],
                "summary": {b: v for x in both for b, v in x["summary"].items()},
                "per_trial": {b: v for x in both for b, v in x["per_trial"].items()},
            }
        )
    r0 = recs[0]
    head = heading(
        r0["trials"], r0["seconds"], r0["system"], r0["terrain"], r0["sensing"] == "truth",
        r0["debounce"], r0["seeds"],
    )  # fmt: skip
    commands = [r["command"] for r in recs]
    footer = "merged from: " + "; ".join(commands)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(table(head, bundles, done, footer))
    merged = {**r0, "command": commands, "bundles": [b for r in recs for b in r["bundles"]]}
    merged["rows"] = done
    merged["wall_s"] = sum(r["wall_s"] for r in recs)
    merged["provenance"] = provenance(seed_base=r0["seeds"][0], merged_from=len(recs))
    (out / "results.json").write_text(json.dumps(merged, indent=1) + "\n")
    print((out / "table.md").read_text(), end="")
    return 0


def _merge_main(args: list[str]) -> int:
    """``python scripts/robustness.py merge DIR DIR ... --out OUT``; a DIR is a folder, or the id of
    a committed run in the results store (``robustness/NAME``)."""
    m = cli.ArgumentParser(prog="python scripts/robustness.py merge", description=merge.__doc__)
    m.add_argument(
        "dirs",
        type=lambda t: cli.existing_dir(t if Path(t).is_dir() else str(RESULTS / t)),
        nargs="+",
    )
    m.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ma = m.parse_args(args)
    return merge([Path(d) for d in ma.dirs], ma.out)


def _row(name: str, scale: float, per: dict[str, list[Any]]) -> dict[str, Any]:
    """One perturbation row of ``results.json``: each bundle's summary and its trials."""
    from toolchain.evaluate import summarise

    keep = ("seed", "hits", "misses", "forward_cm_s")
    return {
        "perturbation": name,
        "scale": scale,
        "summary": {b: summarise(rs) for b, rs in per.items()},
        "per_trial": {
            b: [{k: getattr(r, k) for k in keep} | {"diverged": r.diverged} for r in rs]
            for b, rs in per.items()
        },
    }


def _record(
    a: argparse.Namespace,
    command: str,
    complete: bool,
    names: tuple[str, ...],
    seeds: list[int],
    done: list[dict[str, Any]],
    wall_s: float,
) -> dict[str, Any]:
    """What ``results.json`` holds: the run's settings and its rows so far."""
    from sim.physics.perturb import NOMINAL

    return {
        "command": command,
        "complete": complete,
        "bundles": [str(b) for b in a.bundle],
        "sensing": "truth" if a.truth else "onboard",
        "debounce": a.debounce,
        "system": a.system,
        "terrain": a.terrain,
        "trials": a.trials,
        "seconds": a.seconds,
        "seeds": seeds,
        "nominal": {n: vars(NOMINAL[n]) for n in names},
        "rows": done,
        "wall_s": round(wall_s, 1),
    }


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    args = sys.argv[1:] if argv is None else argv
    if args and args[0] == "merge":
        return _merge_main(args[1:])

    from sim.physics.perturb import Perturbation
    from sim.physics.worldspec import WorldSpec
    from toolchain.eval_job import trial as _eval_trial
    from toolchain.evaluate import eval_seeds
    from toolchain.pool import run_parallel

    a = parse_args(argv)
    command = "python scripts/robustness.py " + " ".join(args)
    names = tuple(a.only) if a.only else Perturbation.names()
    bundles = [Path(b).name for b in a.bundle]
    if len(set(bundles)) != len(bundles):
        raise SystemExit("robustness: two bundles with the same directory name")
    specs = [controller_spec(b, a.truth, a.debounce) for b in a.bundle]
    seeds = eval_seeds(a.trials, a.seed_base)
    head = heading(a.trials, a.seconds, a.system, a.terrain, a.truth, a.debounce, seeds)
    todo = rows(names, a.scales)
    a.out.mkdir(parents=True, exist_ok=True)
    done: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def write(complete: bool) -> None:
        wall = time.perf_counter() - t0
        footer = f"wall time {wall:.0f} s; command: {command}"
        if not complete:
            footer += f" (incomplete: {len(done)} of {len(todo)} rows)"
        (a.out / "table.md").write_text(table(head, bundles, done, footer))
        record = _record(a, command, complete, names, seeds, done, wall)
        record["provenance"] = provenance(seed_base=seeds[0])
        (a.out / "results.json").write_text(json.dumps(record, indent=1) + "\n")

    jobs = [(spec, s, a.seconds, False, 0.0) for spec in specs for s in seeds]
    with tqdm(
        total=len(todo) * len(jobs), desc="robustness", unit="trial", disable=a.no_progress
    ) as bar:
        for name, scale in todo:
            bar.set_postfix_str(f"{name}={scale:g}")
            world = WorldSpec(
                system=a.system, terrain=a.terrain, perturb=((name, scale),) if scale else ()
            )
            results = []
            for r, _ in run_parallel(world, _eval_trial, jobs, a.workers):
                results.append(r)
                bar.update(1)
            n = len(seeds)
            done.append(
                _row(name, scale, {b: results[i * n : (i + 1) * n] for i, b in enumerate(bundles)})
            )
            write(complete=False)
    write(complete=True)
    print((a.out / "table.md").read_text(), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
