"""The release tags, from CHANGELOG.md (``make tags``). setuptools-scm takes the package's version
from the newest ``vX.Y.Z`` tag, but a tag lives beside the history, not in it: a copy of the
repository made without tags (or a transport that carries commits only) has none, and then
every build says ``0.1.devN``. So each release section of CHANGELOG.md names its commit
(``Release commit: `HASH```), and this script makes the tags a clone lacks from them.

``python scripts/release_tags.py`` lists them (release, date, commit, tag present or not);
``--create`` makes the missing ones (annotated, at the named commit); ``--check`` exits 1 if a
release names no commit, a commit that is not in the history, or CITATION.cff's version and
date are not the newest release's.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEADER = re.compile(r"^## (\d+\.\d+\.\d+) — (\d{4}-\d{2}-\d{2})\s*$")
COMMIT = re.compile(r"^Release commit: `([0-9a-f]{7,40})`")


@dataclass(frozen=True)
class Release:
    version: str
    date: str
    commit: str  # as CHANGELOG.md names it ("" if it names none)

    @property
    def tag(self) -> str:
        return f"v{self.version}"


def releases(changelog: str) -> list[Release]:
    """CHANGELOG.md's releases, newest first, each with the commit its section names."""
    out: list[Release] = []
    for line in changelog.splitlines():
        if m := HEADER.match(line):
            out.append(Release(m[1], m[2], ""))
        elif (m := COMMIT.match(line)) and out and not out[-1].commit:
            out[-1] = Release(out[-1].version, out[-1].date, m[1])
    return out


def _git(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=False)


def problems(rels: list[Release], citation: str) -> list[str]:
    """What is wrong with the releases as CHANGELOG.md and CITATION.cff state them."""
    bad = []
    for r in rels:
        if not r.commit:
            bad.append(f"{r.version}: no 'Release commit:' line in its section")
        elif _git("cat-file", "-e", f"{r.commit}^{{commit}}").returncode != 0:
            bad.append(f"{r.version}: commit {r.commit} is not in this history")
    if rels:
        new = rels[0]
        version = re.search(r"^version:\s*(\S+)", citation, re.M)
        date = re.search(r"^date-released:\s*(\S+)", citation, re.M)
        if not version or version[1] != new.version:
            bad.append(f"CITATION.cff version is not the newest release's ({new.version})")
        if not date or date[1] != new.date:
            bad.append(f"CITATION.cff date-released is not the newest release's ({new.date})")
    return bad


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python scripts/release_tags.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--create", action="store_true", help="make the tags this clone lacks")
    p.add_argument("--check", action="store_true", help="exit 1 on any problem")
    a = p.parse_args(argv)
    rels = releases((ROOT / "CHANGELOG.md").read_text())
    bad = problems(rels, (ROOT / "CITATION.cff").read_text())
    for line in bad:
        print(f"release_tags: {line}", file=sys.stderr)
    if bad and (a.check or a.create):
        return 1
    for r in rels:
        have = _git("rev-parse", "-q", "--verify", f"refs/tags/{r.tag}").returncode == 0
        if not have and a.create:
            made = _git("tag", "-a", r.tag, r.commit, "-m", f"superball {r.version} ({r.date})")
            if made.returncode != 0:
                print(f"release_tags: {r.tag}: {made.stderr.strip()}", file=sys.stderr)
                return 1
            have = True
        print(f"{r.tag}  {r.date}  {r.commit}  {'tagged' if have else 'no tag here'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
