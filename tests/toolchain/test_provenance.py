"""What made a result (``onboard.provenance``, ``toolchain.fingerprint``)."""

from __future__ import annotations

import subprocess

import pytest

from onboard.provenance import NUMERIC_LIBRARIES, git_state, provenance


def test_provenance_names_the_commit_the_libraries_and_the_callers_keys():
    p = provenance(seed_base=4_000_000)
    assert p["seed_base"] == 4_000_000 and set(p["libraries"]) == set(NUMERIC_LIBRARIES)
    assert p["libraries"]["numpy"] and p["python"].count(".") == 2
    commit, dirty = git_state()
    assert p["commit"] == commit and p["dirty"] == dirty
    if commit is not None:  # a checkout (not an installed wheel)
        assert len(commit) == 40 and isinstance(dirty, bool)


def test_a_tracked_change_makes_the_tree_dirty_and_an_untracked_file_or_the_store_does_not(
    tmp_path,
):
    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    git("init", "-q")
    git("-c", "user.email=a@b", "-c", "user.name=a", "commit", "-q", "--allow-empty", "-m", "x")
    (tmp_path / "f").write_text("1")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "r.json").write_text("{}")
    git("add", "f", "results")
    git("-c", "user.email=a@b", "-c", "user.name=a", "commit", "-q", "-m", "f")
    (tmp_path / "new").write_text("untracked")
    commit, dirty = git_state.__wrapped__(tmp_path)
    assert commit and dirty is False
    (tmp_path / "results" / "r.json").write_text('{"regenerated": 1}')  # a result written
    assert git_state.__wrapped__(tmp_path)[1] is False
    (tmp_path / "f").write_text("2")
    assert git_state.__wrapped__(tmp_path)[1] is True
    assert git_state.__wrapped__(tmp_path / "nowhere") == (None, None)


def test_the_fingerprint_follows_what_the_trials_depend_on():
    pytest.importorskip("dartpy")
    from sim.physics.worldspec import WorldSpec
    from toolchain.fingerprint import trial_fingerprint

    a = trial_fingerprint(WorldSpec(), 1_000_000)
    assert a == trial_fingerprint(WorldSpec(), 1_000_000)  # deterministic
    b = trial_fingerprint(WorldSpec(), 1_000_001)
    assert b["sim"] == a["sim"] and b["terrain"] == a["terrain"]
    assert b["start"] != a["start"] and b["task"] != a["task"]
    c = trial_fingerprint(WorldSpec(system="fast"), 1_000_000)
    assert c["sim"] != a["sim"]
    d = trial_fingerprint(WorldSpec(terrain="ascent", slope_deg=20.0), 1_000_000)
    e = trial_fingerprint(WorldSpec(terrain="ascent", slope_deg=25.0), 1_000_000)
    assert d["terrain"] != e["terrain"] != a["terrain"]
