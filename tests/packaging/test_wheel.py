"""Issue 19, finding 1: the package as a user installs it. Build the wheel, install it into a fresh
virtual environment and, from a folder outside the checkout, run the onboard service against the
simulated robot with a shipped bundle named by its name only.

The fresh environment gets the wheel and nothing of the checkout; its third-party dependencies
(numpy, dartpy, ...) are borrowed from this environment through a ``.pth`` line, so that the test
needs no download (a ``.pth`` line adds the folder only: the checkout's editable-install hook in it
is not run, which the test checks by where ``onboard`` is imported from)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

pytest.importorskip("dartpy")

ROOT = Path(__file__).resolve().parents[2]


def _run(cmd: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(
        cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env, check=False
    )


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("wheel")
    # the wheel is built from a copy of what git would commit: a checkout's stale build/ folder
    # (setuptools reuses it) cannot hide a file missing from the package
    files = _run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT)
    assert files.returncode == 0, files.stderr
    src = tmp / "src"
    for name in filter(None, files.stdout.split("\0")):
        if (ROOT / name).is_file() and name.split("/")[0] not in ("results", "tests"):
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    build = _run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(tmp / "dist"), str(src)],
        cwd=tmp,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    (wheel,) = (tmp / "dist").glob("superball-*.whl")
    venv = tmp / "venv"
    made = _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp)
    assert made.returncode == 0, made.stderr
    py = venv / "bin" / "python"
    site = _run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp)
    (Path(site.stdout.strip()) / "_superball_test_deps.pth").write_text(
        sysconfig.get_paths()["purelib"] + "\n"
    )
    inst = _run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(py),
            "install",
            "--no-deps",
            "-q",
            str(wheel),
        ],
        cwd=tmp,
    )
    assert inst.returncode == 0, inst.stderr
    work = tmp / "elsewhere"
    work.mkdir()
    return py, work


def test_the_installed_package_is_the_wheel_with_its_data(installed: tuple[Path, Path]) -> None:
    py, work = installed
    r = _run(
        [str(py), "-c",
         "import onboard, onboard.calibration_file as c, onboard.bundle as b; "
         "print(onboard.__file__); c.load_calibration(None); "
         "print(b.resolve_bundle('gps-sync-flat-normal'))"],
        cwd=work,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    where, bundle = r.stdout.split()
    assert str(py.parents[1]) in where and str(ROOT) not in where
    assert str(py.parents[1]) in bundle
    ver = _run([str(py.parent / "superball-onboard"), "--version"], cwd=work)
    assert ver.returncode == 0 and ver.stdout.strip().startswith("superball-onboard "), ver


def test_the_installed_service_drives_the_simulated_robot(installed: tuple[Path, Path]) -> None:
    py, work = installed
    r = _run(
        [str(py), "-m", "sim.hil", "--seconds", "3", "--bundle", "gps-sync-flat-normal",
         "--out", "o", "--prefix", "wheel"],
        cwd=work,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "wheel: distance_m=" in r.stdout and "ticks=30" in r.stdout, r.stdout
    summary = json.loads((work / "o" / "result.json").read_text())
    assert summary["ticks"] == 30
