"""Issue 45, finding 1: ``docs/deploy.md``'s install steps, performed as written into a temporary
root, give a service that finds its bundle and calibration and runs against the simulated robot
with the installed ``service.toml``; a service that holds for a missing file says why to systemd
(``STATUS=``), not only in the journal."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from onboard.bundle import resolve_bundle
from onboard.calibration_file import load_calibration
from onboard.config import load_config, parse_config, to_toml

ROOT = Path(__file__).resolve().parents[2]
SYSTEM_STEPS = ("systemd-sysusers", "systemctl")  # need a running systemd: left out here


def install_steps() -> list[str]:
    """The ``sh`` block of ``docs/deploy.md``'s "Install" section: its commands (a line, or lines
    continued with ``\\``)."""
    text = (ROOT / "docs" / "deploy.md").read_text()
    m = re.search(r"^## Install\n.*?```sh\n(.*?)```", text, re.S | re.M)
    assert m, "docs/deploy.md has no Install section with an sh block"
    return [" ".join(c.split()) for c in m.group(1).replace("\\\n", " ").splitlines() if c.strip()]


def in_root(line: str, root: Path) -> str:
    return line.replace("/opt/superball", f"{root}/opt/superball").replace(
        " /etc/", f" {root}/etc/"
    )


def perform_install(root: Path) -> list[str]:
    """The steps into ``root``: the venv is this interpreter's environment (it has the package,
    which the wheel step would install), the systemd steps are returned, not run."""
    left_out = []
    for line in install_steps():
        if line.startswith(SYSTEM_STEPS):
            left_out.append(line)
        elif line.startswith("python3.11 -m venv "):
            venv = Path(in_root(line.split()[-1], root))
            venv.parent.mkdir(parents=True)
            venv.symlink_to(sys.prefix, target_is_directory=True)
        elif "/bin/pip install " in line:
            assert "dist/superball-" in line  # what `make dist` writes
        else:
            subprocess.run(["bash", "-ec", in_root(line, root)], cwd=ROOT, check=True)
    return left_out


def test_the_documented_install_gives_a_service_that_runs_against_the_simulated_robot(
    tmp_path, monkeypatch
):
    pytest.importorskip("dartpy")
    from sim.hil import run_hil

    monkeypatch.delenv("SUPERBALL_MODELS", raising=False)
    root = tmp_path / "root"
    left_out = perform_install(root)
    assert [s.split()[0] for s in left_out] == ["systemd-sysusers", "systemctl"]
    for f in ("etc/systemd/system/superball-onboard.service", "opt/superball/bin/superball-can-up",
              "etc/sysusers.d/superball.conf", "etc/udev/rules.d/60-superball.rules"):  # fmt: skip
        assert (root / f).is_file(), f
    assert os.access(root / "opt/superball/bin/superball-can-up", os.X_OK)
    cfg = load_config(root / "etc/superball/service.toml")
    # what the unit starts, with the file the unit names; every file it names is installed
    unit = (root / "etc/systemd/system/superball-onboard.service").read_text()
    start = re.search(r"^ExecStart=(\S+) --config (\S+)$", unit, re.M)
    assert start and start.group(2) == "/etc/superball/service.toml"
    service = Path(in_root(start.group(1), root))
    assert service.is_file() or service.is_symlink(), service
    calibration = root / cfg.files.calibration.lstrip("/")
    assert cfg.files.calibration.startswith("/etc/superball/") and calibration.is_file()
    load_calibration(calibration)
    assert resolve_bundle(cfg.files.bundle).is_dir()  # a registry name, from the package
    # the installed file with its one absolute path under the root (what a chroot would do)
    own = tmp_path / "service.toml"
    own.write_text(to_toml(replace(cfg, files=replace(cfg.files, calibration=str(calibration)))))
    res = run_hil(
        seconds=10.0,
        service_cmd=[str(service)],
        service_config_file=own,
        out_dir=tmp_path / "hil",
    )
    assert res.ticks >= 95 and res.hold_ticks <= 5, res.line()  # in RUN, not holding
    assert res.distance_m > 0.2, res.line()  # and it rolls


def test_a_service_holding_for_a_missing_file_tells_systemd_why_and_then_that_it_runs(
    tmp_path, monkeypatch
):
    import onboard.service as service

    told: list[str] = []
    monkeypatch.setattr(service, "sd_notify", told.append)
    bundle = tmp_path / "bundle"
    svc = service.Service(
        parse_config(
            f'[bus]\ninterface = "virtual"\n[files]\nbundle = "{bundle}"\nretry_s = 0.1\n'
            f'[telemetry]\ndir = "{tmp_path / "tel"}"\nbus_log = false\n'
        )
    )
    try:
        status = [m for m in told if m.startswith("STATUS=")]
        assert len(status) == 1 and status[0].startswith("STATUS=holding: bundle: ")
        assert str(bundle) in status[0] and "\n" not in status[0]
        svc._load_files()  # a retry that finds the same fault tells nothing new
        assert len([m for m in told if m.startswith("STATUS=")]) == 1
        shutil.copytree(resolve_bundle("gps-sync-flat-normal"), bundle)
        svc._load_files()
        assert told[-1] == f"STATUS=running {bundle}" and not svc.file_faults
    finally:
        svc.io.close()
        svc.telemetry.close(timeout_s=1.0)


def test_hil_refuses_another_service_in_its_own_thread_and_a_config_whose_bundle_is_missing(
    tmp_path, capsys
):
    pytest.importorskip("dartpy")
    from sim import hil

    with pytest.raises(SystemExit) as e:
        hil.main(["--service-cmd", "/opt/x/superball-onboard", "--transport", "virtual"])
    assert e.value.code == 2 and "--transport tcp" in capsys.readouterr().err
    bad = tmp_path / "service.toml"
    bad.write_text('[files]\nbundle = "no-such-bundle"\n')
    with pytest.raises(SystemExit) as e:
        hil.main(["--service-config", str(bad), "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "no-such-bundle" in capsys.readouterr().err
