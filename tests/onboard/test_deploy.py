"""Issue 19, finding 4: the systemd unit verifies with the install paths substituted, is sandboxed
(``systemd-analyze security`` exposure), and its link set-up survives a restart on a link that is
already up (the old ``ip link set can0 up type can bitrate ...`` failed there with EBUSY)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"


def _unit(tmp_path: Path) -> Path:
    text = (DEPLOY / "superball-onboard.service").read_text()
    text = text.replace(
        "/opt/superball/.venv/bin/superball-onboard",
        str(Path(sys.executable).parent / "superball-onboard"),
    )
    text = text.replace("/opt/superball/bin/superball-can-up", str(DEPLOY / "superball-can-up"))
    text = text.replace("/opt/superball", str(ROOT))
    unit = tmp_path / "superball-onboard.service"
    unit.write_text(text)
    return unit


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd tools here")
def test_the_unit_verifies_and_is_sandboxed(tmp_path):
    unit = _unit(tmp_path)
    v = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    assert v.returncode == 0 and not v.stderr.strip(), v.stderr
    s = subprocess.run(
        ["systemd-analyze", "security", "--offline=true", "--no-pager", str(unit)],
        capture_output=True, text=True,
    )  # fmt: skip
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", s.stdout + s.stderr)
    assert m, s.stdout + s.stderr
    assert float(m.group(1)) <= 2.0, s.stdout  # 9.6 UNSAFE before; 1.4 now
    text = unit.read_text()
    assert "User=superball" in text and "CapabilityBoundingSet=\n" in text
    assert "u superball " in (DEPLOY / "sysusers-superball.conf").read_text()


def _can_up(tmp_path: Path, state: str) -> list[str]:
    """Run superball-can-up against a stand-in ``ip`` that shows ``state`` and records calls."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    calls = tmp_path / "calls"
    calls.write_text("")
    fake = bin_dir / "ip"
    fake.write_text(
        "#!/bin/sh\n"
        f'echo "$*" >> {calls}\n'
        f'if [ "$1" = "-details" ]; then printf "%s\\n" "{state}"; fi\n'
    )
    fake.chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_dir}:{os.environ['PATH']}")
    r = subprocess.run(
        [str(DEPLOY / "superball-can-up"), "can0", "1000000"],
        env=env,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    return [c for c in calls.read_text().splitlines() if not c.startswith("-details")]


def test_the_link_set_up_is_idempotent(tmp_path):
    up = "3: can0: <NOARP,UP,LOWER_UP,ECHO> mtu 16 state UP\n    can state ERROR-ACTIVE\n    bitrate 1000000 sample-point 0.750"
    assert _can_up(tmp_path, up) == [], "a restart leaves an up link at the bitrate alone"
    other = up.replace("bitrate 1000000", "bitrate 500000")
    assert _can_up(tmp_path, other) == [
        "link set can0 down", "link set can0 type can bitrate 1000000", "link set can0 up"
    ]  # fmt: skip
    down = "3: can0: <NOARP,ECHO> mtu 16 state DOWN\n    can state STOPPED"
    assert _can_up(tmp_path, down) == ["link set can0 type can bitrate 1000000", "link set can0 up"]
