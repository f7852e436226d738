"""Issue 19, finding 1: the package as a user installs it. Build the wheel, install it into a fresh
virtual environment and, from a folder outside the checkout, run the onboard service against the
simulated robot with a shipped bundle named by its name only.

The fresh environment gets the wheel and nothing of the checkout; its third-party dependencies
(numpy, dartpy, ...) are borrowed from this environment through a ``.pth`` line, so that the test
needs no download (a ``.pth`` line adds the folder only: the checkout's editable-install hook in it
is not run, which the test checks by where ``onboard`` is imported from).

Issue 45, finding 3: the robot computer's install is the wheel with its base requirements only
(the ``.pth`` folder then holds only the closure of those, no ``sim`` or ``toolchain`` extra): its
simulator and toolchain commands say which extra they need, and its ``superball-onboard`` is
flown from this environment by ``sim.hil --service-cmd`` for 10 s."""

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
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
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
    (built,) = (tmp / "dist").glob("superball-*.whl")
    return built


def _venv_with_wheel(wheel: Path, tmp: Path, deps: Path) -> Path:
    """A fresh environment with the wheel installed, its dependencies borrowed from ``deps``
    through a ``.pth`` line; its python."""
    venv = tmp / "venv"
    made = _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp)
    assert made.returncode == 0, made.stderr
    py = venv / "bin" / "python"
    site = _run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp)
    (Path(site.stdout.strip()) / "_superball_test_deps.pth").write_text(f"{deps}\n")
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
    return py


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The wheel with every dependency of this environment (a workstation)."""
    tmp = tmp_path_factory.mktemp("workstation")
    py = _venv_with_wheel(wheel, tmp, Path(sysconfig.get_paths()["purelib"]))
    work = tmp / "elsewhere"
    work.mkdir()
    return py, work


def _base_dependencies(tmp: Path) -> Path:
    """A folder holding only the distributions the package's base requirements need (no extra):
    links to their installed files, the closure of ``superball``'s requirements."""
    from importlib.metadata import distribution

    from packaging.requirements import Requirement

    out = tmp / "base-deps"
    out.mkdir()
    seen: set[str] = set()
    todo = [str(r) for r in distribution("superball").requires or []]
    while todo:
        req = Requirement(todo.pop())
        if req.marker is not None and not req.marker.evaluate({"extra": ""}):
            continue
        d = distribution(req.name)
        key = d.metadata["Name"].lower().replace("_", "-")
        if key in seen:
            continue
        seen.add(key)
        todo += [str(r) for r in d.requires or []]
        for top in {f.parts[0] for f in d.files or [] if ".." not in f.parts}:
            src = Path(str(d.locate_file(top)))
            if src.exists() and not (out / top).exists():
                (out / top).symlink_to(src)
    assert {"numpy", "onnxruntime", "python-can"} <= seen and "dartpy" not in seen
    return out


@pytest.fixture(scope="module")
def robot(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel as the robot computer installs it: the base requirements only (no sim, no
    toolchain extra); its ``superball-onboard``."""
    tmp = tmp_path_factory.mktemp("robot")
    py = _venv_with_wheel(wheel, tmp, _base_dependencies(tmp))
    return py.parent / "superball-onboard"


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


def test_the_robot_install_has_no_simulator_and_says_which_extra_it_would_need(robot: Path):
    py = robot.parent / "python"
    for cmd in ([str(py), "-m", "sim.hil", "--seconds", "1"],
                [str(robot.parent / "superball-toolchain"), "--help"]):  # fmt: skip
        r = _run(cmd, cwd=robot.parent)
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
        assert ".whl[sim" in r.stderr and "missing: dartpy" in r.stderr
    ok = _run([str(robot), "--version"], cwd=robot.parent)
    assert ok.returncode == 0 and ok.stdout.startswith("superball-onboard "), ok.stderr


def test_the_robot_computers_installed_service_flies_in_hil_for_10_s(robot: Path, tmp_path):
    r = _run(
        [sys.executable, "-m", "sim.hil", "--service-cmd", str(robot), "--seconds", "10",
         "--bundle", "gps-sync-flat-normal", "--out", str(tmp_path / "o"), "--prefix", "robot"],
        cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    assert res["ticks"] == 100 and res["hold_ticks"] <= 5 and res["distance_m"] > 0.2, res
