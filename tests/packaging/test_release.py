"""Issue 45, finding 2: the version comes from git tags, and the tags can be made again from the
repository itself (CHANGELOG.md names each release's commit; ``scripts/release_tags.py``)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
import release_tags  # noqa: E402

needs_git = pytest.mark.skipif(
    shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs the git history"
)


@needs_git
def test_every_release_names_a_commit_of_the_history_and_citation_is_the_newest():
    rels = release_tags.releases((ROOT / "CHANGELOG.md").read_text())
    assert [r.version for r in rels][-2:] == ["0.2.0", "0.1.0"]
    assert release_tags.problems(rels, (ROOT / "CITATION.cff").read_text()) == []
    for r in rels:  # the named commit is the release: its CHANGELOG does not know later ones
        newer = [x for x in rels if x.version > r.version]
        text = subprocess.run(["git", "show", f"{r.commit}:CHANGELOG.md"], cwd=ROOT,
                              capture_output=True, text=True).stdout  # fmt: skip
        assert all(f"## {x.version} " not in text for x in newer), r


def test_a_release_without_a_commit_or_a_stale_citation_is_found():
    text = "## 1.0.0 — 2027-01-01\n\n### Added\n- x\n\n## 0.2.0 — 2026-12-22\n\nRelease commit: `b5fec1e`\n"
    rels = release_tags.releases(text)
    assert [(r.version, r.commit) for r in rels] == [("1.0.0", ""), ("0.2.0", "b5fec1e")]
    bad = release_tags.problems(rels, "version: 0.2.0\ndate-released: 2026-12-22\n")
    assert any("1.0.0: no 'Release commit:'" in b for b in bad)
    assert any("CITATION.cff version" in b for b in bad) and any("date-released" in b for b in bad)


@needs_git
def test_a_clone_without_tags_gets_them_back_and_builds_the_release_version(tmp_path):
    scm = pytest.importorskip("setuptools_scm")
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", "--no-tags", "--shared", str(ROOT), str(clone)],
                   check=True)  # fmt: skip
    before = scm.get_version(root=str(clone), fallback_version="0.0.0+unknown")
    r = subprocess.run([sys.executable, "scripts/release_tags.py", "--create"], cwd=clone,
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "v0.2.0" in r.stdout and "tagged" in r.stdout
    after = scm.get_version(root=str(clone))
    newest = release_tags.releases((ROOT / "CHANGELOG.md").read_text())[0].version
    major, minor, patch = (int(x) for x in newest.split("."))
    # at the release commit itself the version is the release's; after it, the next patch's dev
    assert after == newest or after.startswith(f"{major}.{minor}.{patch + 1}.dev"), after
    assert not before.startswith(newest)  # without the tags the version was not the release's
