"""Issue 45, finding 3: the robot computer installs the onboard service alone; a command of the
simulator or the toolchain run there says which extra to install, in one line, instead of a
``ModuleNotFoundError`` traceback (``onboard.extras``). The missing library is simulated by
``sys.modules[name] = None`` (what an import of it then finds: nothing)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from onboard.extras import EXTRAS, MissingExtraError, missing, require


def _run_without(module: str, blocked: str, *args: str) -> subprocess.CompletedProcess[str]:
    code = (
        f"import sys, runpy; sys.modules[{blocked!r}] = None; sys.argv = ['x', *{list(args)!r}]; "
        f"runpy.run_module({module!r}, run_name='__main__', alter_sys=True)"
    )
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )


@pytest.mark.parametrize(
    ("module", "blocked", "extra"),
    [
        ("sim.hil", "dartpy", "sim"),
        ("toolchain", "torch", "sim,toolchain"),
        ("toolchain", "dartpy", "sim,toolchain"),
    ],  # fmt: skip
)
def test_a_command_without_its_extra_says_what_to_install_in_one_line(module, blocked, extra):
    r = _run_without(module, blocked, "--help")
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("error: ") and f'pip install -e ".[{extra}]"' in line
    assert f'superball-VERSION-py3-none-any.whl[{extra}]"' in line
    assert f"missing: {blocked}" in line


def test_the_onboard_service_needs_no_extra_and_a_present_extra_passes():
    r = _run_without("onboard.daemon", "dartpy", "--help")
    assert r.returncode == 0 and "superball-onboard" in r.stdout, r.stderr
    require("sim", "toolchain", what="this test")  # installed here: nothing raised
    assert missing(("no_such_module_x",)) == ["no_such_module_x"]
    assert set(EXTRAS) == {"sim", "toolchain", "telemetry"}
    assert issubclass(MissingExtraError, ModuleNotFoundError)  # code catching that still does
