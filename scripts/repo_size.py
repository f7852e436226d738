"""``make size``: what ``results/`` and ``models/`` hold, what the working tree would add to the
repository there (new and changed files, not yet committed), and the size of ``.git``: the
repository is the only artifact store, and every committed byte stays in its history
(``docs/results.md``, the artifact budget).

    python scripts/repo_size.py            # the summary
    python scripts/repo_size.py --list     # also every file the working tree would add
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("results", "models")
# the artifact budget (docs/results.md): what one new evaluation folder / training run may add
BUDGETS = {"eval": 300 * 1024, "train": 3 * 2**20}


def _git(*args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True
    ).stdout


def _size(paths: list[str]) -> int:
    return sum((ROOT / p).stat().st_size for p in paths if (ROOT / p).is_file())


def _mib(n: int) -> str:
    return f"{n / 2**20:.2f} MiB"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--list", action="store_true", help="list the files the tree would add")
    a = p.parse_args(argv)
    over = 0
    for folder in FOLDERS:
        tracked = [x for x in _git("ls-files", "--", folder).splitlines() if x]
        status = _git("status", "--porcelain", "--untracked-files=all", "--", folder)
        adds = [line[3:] for line in status.splitlines() if "D" not in line[:2]]
        print(
            f"{folder}/: {len(tracked)} committed files, {_mib(_size(tracked))}; the working "
            f"tree adds {len(adds)} files, {_mib(_size(adds))}"
        )
        if a.list:
            for f in sorted(adds, key=lambda f: -_size([f])):
                print(f"  {_mib(_size([f])):>10}  {f}")
        over += _over_budget(adds) if folder == "results" else 0
    git_dir = Path(_git("rev-parse", "--git-dir").strip())
    git_dir = git_dir if git_dir.is_absolute() else ROOT / git_dir
    total = sum(f.stat().st_size for f in git_dir.rglob("*") if f.is_file())
    print(f".git: {_mib(total)}")
    return 1 if over else 0


def _over_budget(adds: list[str]) -> int:
    """Print the new evaluation folders and training runs over their budget; how many."""
    groups: dict[tuple[str, str], list[str]] = {}
    for f in adds:
        parts = Path(f).parts
        for kind in BUDGETS:
            if kind in parts[:-1]:
                i = parts.index(kind)
                if len(parts) > i + 2:  # a file inside eval/NAME/ or train/NAME/
                    groups.setdefault((kind, str(Path(*parts[: i + 2]))), []).append(f)
    over = 0
    for (kind, folder), files in sorted(groups.items()):
        size = _size(files)
        if size > BUDGETS[kind]:
            over += 1
            print(
                f"  over budget: {folder} adds {_mib(size)} (a new {kind} folder: {_mib(BUDGETS[kind])})"
            )
    return over


if __name__ == "__main__":
    raise SystemExit(main())
