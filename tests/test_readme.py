"""Issue 19, finding 5: every command in the README runs as written.

Each command of the README's ``sh`` blocks runs in a scratch folder laid out like the checkout
(links to its folders; ``out/`` and ``runs/`` are the scratch folder's own):

* all of them with ``SUPERBALL_PARSE_ONLY=1``, which makes every program stop with status 0 right
  after its arguments parsed (``onboard.cli.ArgumentParser``): wrong flags, a missing required
  option, a path that does not exist fail here;
* the short ones (``SHORT``: well under a minute each) to the end, with status 0;
* ``make demo`` to the end, and its last line must be the line the README shows.

``make test`` is the command running this test, so it is not run again.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
from pathlib import Path

import pytest

pytest.importorskip("dartpy")

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
SHORT = (
    "-m onboard.bus.codec",
    "--help",
    "-m sim.render --terrain rough --out",  # the 10 s default; the 100 s policy GIF only parses
)


def _commands() -> list[str]:
    """The commands of the README's ``sh`` blocks: a line, or lines continued with ``\\``; a
    comment after two spaces or on a line of its own is not part of one."""
    cmds = []
    for block in re.findall(r"```sh\n(.*?)```", README, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            if line.startswith((".venv/bin/", "make ")):
                cmds.append(" ".join(line.split()))
    return cmds


COMMANDS = _commands()


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("readme")
    for p in ROOT.iterdir():
        if p.name not in ("out", "runs", ".git"):
            (d / p.name).symlink_to(p)
    return d


def _run(cmd: str, cwd: Path, parse_only: bool, timeout: float) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, MPLBACKEND="Agg")
    env.pop("SUPERBALL_PARSE_ONLY", None)
    if parse_only:
        env["SUPERBALL_PARSE_ONLY"] = "1"
    return subprocess.run(
        shlex.split(cmd), cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


def test_the_readme_has_its_two_commands_and_the_rest() -> None:
    assert COMMANDS[:2] == ["make demo", "make test"]
    assert len(COMMANDS) >= 15


def test_the_readme_commands_fit_in_100_characters_a_line() -> None:
    long = [line for block in re.findall(r"```sh\n(.*?)```", README, re.S)
            for line in block.splitlines() if len(line) > 100]  # fmt: skip
    assert not long, long


@pytest.mark.parametrize("cmd", [c for c in COMMANDS if not c.startswith("make ")])
def test_every_readme_command_parses_as_written(scratch: Path, cmd: str) -> None:
    r = _run(cmd, scratch, parse_only=True, timeout=120)
    assert r.returncode == 0, f"{cmd}\n{r.stdout}\n{r.stderr}"


@pytest.mark.parametrize("cmd", [c for c in COMMANDS if any(s in c for s in SHORT)])
def test_the_short_readme_commands_run_to_the_end(scratch: Path, cmd: str) -> None:
    r = _run(cmd, scratch, parse_only=False, timeout=300)
    assert r.returncode == 0, f"{cmd}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"


def test_make_demo_prints_the_readme_line(scratch: Path) -> None:
    shown = re.search(r"```\n(demo: .*)\n```", README)
    assert shown, "the README shows the demo's last line"
    # -o: the environment running this suite is set up; make must not reinstall it from the
    # scratch folder (a stale stamp would point the editable install there)
    r = _run(
        "make --no-print-directory -o .venv/.installed-stamp demo",
        scratch,
        parse_only=False,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    line = r.stdout.strip().splitlines()[-1]
    # the simulated run is lock-step, so every field is the README's but ``pid_overruns``: the
    # 50 Hz PID ticks whose computation outran their period, on the wall clock (0 idle, 1-2 on a
    # slow or busy machine); up to 6 of the 3,000 may overrun
    same = lambda s: re.sub(r" pid_overruns=\d+", "", s)  # noqa: E731
    assert same(line) == same(shown.group(1)), line
    overruns = re.search(r" pid_overruns=(\d+)$", line)
    assert overruns and int(overruns.group(1)) <= 6, line
    assert "WARNING" not in r.stderr, r.stderr[-2000:]
