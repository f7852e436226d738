"""Nothing but the results store's own module names a path into ``results/``: configs name runs
and searches (``run:ID``, ``quickstep:NAME``), commands name bundles, runs and index ids, and
tests use the registry's bundles (``docs/results.md``, "The store and its names")."""

import re
import subprocess

from tests.shipped import ROOT

PATH = re.compile(r"(?<![\w./-])results/[\w.*{-]")  # a path under it, not the folder


def _tracked(*patterns: str) -> list[str]:
    out = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "--", *patterns], capture_output=True, text=True
    )
    return [f for f in out.stdout.splitlines() if (ROOT / f).is_file()]


def _commands(markdown: str) -> list[str]:
    """The lines of a Markdown file's fenced code blocks (the commands it documents)."""
    lines, inside = [], False
    for line in markdown.splitlines():
        if line.lstrip().startswith("```"):
            inside = not inside
        elif inside:
            lines.append(line)
    return lines


def test_no_config_test_or_documented_command_names_a_path_under_results():
    found = []
    for f in _tracked("configs", "tests", "Makefile", "deploy"):
        if f == "tests/results/test_paths.py":
            continue
        for n, line in enumerate((ROOT / f).read_text(errors="replace").splitlines(), 1):
            if PATH.search(line):
                found.append(f"{f}:{n}: {line.strip()}")
    for f in ["README.md", *_tracked("docs/*.md")]:
        for line in _commands((ROOT / f).read_text()):
            if PATH.search(line):
                found.append(f"{f}: {line.strip()}")
    assert not found, "\n".join(found)


def test_every_config_start_names_something_the_store_holds():
    import tomllib

    from toolchain.store import resolve

    for f in _tracked("configs"):
        doc = tomllib.loads((ROOT / f).read_text())
        for key in ("init_checkpoint", "init_quickstep"):
            ref = doc.get(key) or doc.get("gps", {}).get(key)
            if ref:
                assert ref.startswith(("run:", "quickstep:")), f"{f}: {key} = {ref!r}"
                assert resolve(ref).is_file(), f"{f}: {ref}"


def test_every_committed_run_still_resumes_from_its_config():
    """A run in the store resumes from the config of its name (``configs/**/ID.toml``): the two
    are the same experiment as resuming compares them (comments aside, starts by the files
    they name)."""
    from toolchain.gps.run import _without_iterations
    from toolchain.store import RESULTS, TRAIN

    configs = {p.stem: p for p in (ROOT / "configs").rglob("*.toml")}
    compared = 0
    for run in sorted((RESULTS / TRAIN).glob("*/config.toml")):
        cfg = configs.get(run.parent.name)
        if cfg is not None:
            compared += 1
            assert _without_iterations(run.read_text()) == _without_iterations(cfg.read_text()), (
                f"{run.parent.name}: its config.toml and {cfg.relative_to(ROOT)} differ"
            )
    assert compared >= 20
