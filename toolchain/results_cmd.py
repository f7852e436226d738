"""``toolchain results``: the results index as tables, two evaluations compared, and the check
that committed results still hold (``toolchain.index``, ``toolchain.check``, ``toolchain.page``;
``docs/results.md``)."""

from __future__ import annotations

import argparse

from onboard import cli
from toolchain import check, index, page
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
        try:
            o = check.check(id_, a.trials, a.seconds, bundle, workers=a.workers, run=command)
        except KeyboardInterrupt:  # Ctrl-C: the rows checked so far are recorded, this one not
            print(f"check: interrupted at row {k} of {len(jobs)}")
            break
        counts[o.status] = counts.get(o.status, 0) + 1
        label = f"{bundle} on {id_}" if bundle else id_
        print(f"[{k}/{len(jobs)}] {label}: {o.status} ({o.note}; {o.wall_s:.0f} s)", flush=True)
        if not a.no_record:
            check.record(o)
    if not a.no_record and not a.bundles:
        index.write(index.build())
    print("check: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())))
    return 0 if set(counts) <= {"reproduced"} else 1
