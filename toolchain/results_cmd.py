"""``toolchain results``: the results index as tables, two evaluations compared, and the check
that committed results still hold (``toolchain.index``, ``toolchain.check``, ``toolchain.page``;
``docs/results.md``)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from onboard import cli
from sim.physics.params import SYSTEM_NAMES
from toolchain import check, index, page, seeds
from toolchain.check import Runner


def _rows(a: argparse.Namespace) -> list[index.Row]:
    return index.select(index.build(), a.text, a.terrain, a.system, a.status, a.seeds)


def run(a: argparse.Namespace, command: Runner) -> int:
    """``toolchain results``; ``command`` runs a row's command (``toolchain.cli.main``)."""
    if a.compare:
        try:
            print(index.compare(*a.compare))
        except FileNotFoundError as err:
            raise cli.UsageError(str(err)) from err
        return 0
    if a.action == "list":
        rows = _rows(a)
        print(index.format_table(rows))
        print(f"{len(rows)} rows")
        return 0
    if a.action == "index":
        path = index.write(index.build())
        print(f"results: wrote {path}")
        return 0
    if a.action == "regenerate":
        return _regenerate(a, command)
    if a.action == "page":
        path = page.write(index.build())
        print(f"results: wrote {path}")
        return 0
    return _check(a, command)


def _regenerate(a: argparse.Namespace, command: Runner) -> int:
    """Each matching stale row run again in full with today's code, then checked."""
    rows = [r for r in _rows(a) if r.status == "stale"]
    if not rows:
        raise cli.UsageError("results regenerate: no stale row matches")
    for k, r in enumerate(rows, 1):
        print(f"[{k}/{len(rows)}] {r.id}: {r.trials} × {r.seconds:g} s ...", flush=True)
        if check.regenerate(r.id, workers=a.workers, run=command) != 0:
            print(f"results regenerate: {r.id} did not run again; left as it was")
            continue
        o = check.check(r.id, a.trials, None, None, workers=a.workers, run=command)
        check.record(o)
        print(f"  {r.id}: {o.status} ({o.note})", flush=True)
    index.write(index.build())
    return 0


def _check(a: argparse.Namespace, command: Runner) -> int:
    from onboard.registry import load_registry

    jobs: list[tuple[str, str | None]]
    if a.bundles:
        reg = load_registry()
        jobs = [(e.row, name) for name, e in reg.items() if not a.text or a.text in name]
    else:
        jobs = [(r.id, None) for r in _rows(a)]
    if not jobs:
        raise cli.UsageError("results check: no row matches")
    counts: dict[str, int] = {}
    for k, (id_, bundle) in enumerate(jobs, 1):
        label = f"{bundle} on {id_}" if bundle else id_
        print(f"[{k}/{len(jobs)}] {label}: re-running {a.trials} trials ...", flush=True)
        try:
            o = check.check(id_, a.trials, a.seconds, bundle, workers=a.workers, run=command)
        except KeyboardInterrupt:  # Ctrl-C: the rows checked so far are recorded, this one not
            print(f"check: interrupted at row {k} of {len(jobs)}")
            break
        counts[o.status] = counts.get(o.status, 0) + 1
        print(f"[{k}/{len(jobs)}] {label}: {o.status} ({o.note}; {o.wall_s:.0f} s)", flush=True)
        if not a.no_record:
            check.record(o)
    if not a.no_record and not a.bundles:
        index.write(index.build())
    print("check: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())))
    return 0 if set(counts) <= {"reproduced"} else 1


def add_parser(sub: Any, handlers: dict[str, Callable[[argparse.Namespace], int]]) -> None:
    """The ``results`` subcommand's arguments (``toolchain.cli_args.build_parser``)."""
    r = sub.add_parser(
        "results",
        help="query the results index; compare two evaluations; check they still reproduce",
        description="The index of every committed evaluation (results/index.tsv, docs/results.md). "
        "`results [filters]` prints the matching rows; `results --compare A B` two evaluations "
        "side by side, paired on their shared seeds; `results check [filters]` re-runs the first "
        "--trials trials of each matching row with today's code and records reproduced / stale / "
        "cannot-run (results/checks.jsonl); `results check --bundles` runs each registry bundle "
        "(models/registry.toml) on its row's trials; `results regenerate [filters]` runs each "
        "matching stale row again in full with today's code, into its own folder, and checks it; "
        "`results index` regenerates the index and "
        "`results page` the page of current numbers (results/README.md) from it.",
    )
    r.add_argument(
        "action",
        nargs="?",
        choices=["list", "check", "regenerate", "index", "page"],
        default="list",
    )
    r.add_argument(
        "--id",
        dest="text",
        default=None,
        help="rows whose id or controller has TEXT (an exact id: that row alone)",
    )
    r.add_argument("--terrain", default=None, help="flat, rough, ascent, 'rough 25', ...")
    r.add_argument(
        "--system", type=str.lower, choices=SYSTEM_NAMES, default=None, help="test system"
    )
    r.add_argument("--status", choices=["reproduced", "stale", "cannot-run", "unchecked"])
    r.add_argument("--seeds", choices=sorted(seeds.BASES), default=None, help="seed range")
    r.add_argument("--compare", nargs=2, metavar=("A", "B"), help="two index ids side by side")
    r.add_argument(
        "--trials", type=cli.POSITIVE, default=2, help="check: trials re-run per row (default 2)"
    )
    r.add_argument(
        "--seconds", type=cli.number(0.5, 1e4), default=None,
        help="check: run the trials this long and compare their tracks (default: the row's own "
        "length, compared trial for trial)",
    )  # fmt: skip
    r.add_argument(
        "--bundles", action="store_true", help="check: each registry bundle against its row"
    )
    r.add_argument("--no-record", action="store_true", help="check: do not write checks.jsonl")
    r.add_argument("--workers", type=cli.POSITIVE, default=None, help="check: worker processes")
    r.set_defaults(fn=handlers["results"])
