"""The service as a process (``docs/safety.md``, "Files that crash the service or erase data",
"Signals"): signals during start-up, a full disk and a hung disk. Each runs the real
``superball-onboard`` entry point (``python -m onboard.daemon``) in a subprocess on python-can's
virtual bus (no modules answer: the service holds, which is all these need)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from tests.safety.rig import BUNDLE, Rig, telemetry_ticks

ROOT = Path(__file__).resolve().parents[2]


def _config(tmp_path: Path, tel: Path, extra: str = "") -> Path:
    cfg = tmp_path / "service.toml"
    cfg.write_text(
        f'[bus]\ninterface = "virtual"\nchannel = "proc-{time.monotonic_ns()}"\n'
        f'[files]\nbundle = "{BUNDLE}"\n[telemetry]\ndir = "{tel}"\n{extra}'
    )
    return cfg


def _start(script: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )


def _daemon(cfg: Path) -> str:
    return (
        "from onboard.daemon import main\n"
        f"raise SystemExit(main(['--config', {str(cfg)!r}, '--log-level', 'ERROR']))\n"
    )


def _stop(proc: subprocess.Popen[bytes], timeout: float = 10.0) -> tuple[int, float]:
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        rc = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"SIGTERM did not end the service within {timeout:.0f} s")
    return rc, time.monotonic() - t0


def _wait_for_ticks(
    tel: Path, n: int, proc: subprocess.Popen[bytes], limit_s: float = 30.0
) -> None:
    """Until the service has written ``n`` control ticks (a loaded machine starts it slowly)."""
    end = time.monotonic() + limit_s
    while len(telemetry_ticks(tel)) < n and proc.poll() is None and time.monotonic() < end:
        time.sleep(0.2)


# --- signals during start-up -------------------------------------------------------------------


@pytest.mark.parametrize("when_s", [0.3, 1.5])
def test_an_estop_signalled_during_start_up_is_latched_once_running(tmp_path, when_s):
    """SIGUSR1 at 0.3 s and 1.5 s (importing, loading the bundle) killed the service (rc -10):
    the operator's e-stop was lost and systemd restarted it."""
    tel = tmp_path / "tel"
    proc = _start(_daemon(_config(tmp_path, tel)))
    time.sleep(when_s)
    proc.send_signal(signal.SIGUSR1)
    _wait_for_ticks(tel, len(telemetry_ticks(tel)) + 20, proc)  # 2 s of ticks after the signal
    assert proc.poll() is None, f"the service died: rc {proc.returncode}"
    rc, _ = _stop(proc)
    assert rc == 0
    ticks = telemetry_ticks(tel)
    assert len(ticks) >= 15 and all("estop_local" in t["faults"] for t in ticks[-15:])
    if when_s < 1.0:  # before the service existed: latched from its first tick on
        assert all("estop_local" in t["faults"] for t in ticks)


def test_a_release_signalled_during_start_up_does_not_kill_the_service(tmp_path):
    tel = tmp_path / "tel"
    proc = _start(_daemon(_config(tmp_path, tel)))
    for when in (0.3, 1.2):
        time.sleep(when)
        proc.send_signal(signal.SIGUSR2)
    _wait_for_ticks(tel, 5, proc)
    assert proc.poll() is None, f"the service died: rc {proc.returncode}"
    rc, _ = _stop(proc)
    assert rc == 0 and telemetry_ticks(tel)


# --- a full disk ------------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs (needs root and mount, as on the project's machines and CI)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("a size-limited filesystem needs root and mount")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], check=False)
    if r.returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_full_disk_leaves_whole_lines_and_its_fault_clears_when_space_returns(
    tmp_path, small_disk
):
    """After a full disk the telemetry used to resume with one truncated JSON line, and its
    fault never cleared although the documentation said it does."""
    filler = small_disk / "filler"
    filler.write_bytes(b"\0" * (1024 * 1024 - 96 * 1024))  # 96 KiB left
    rig = Rig(tmp_path, telemetry_dir=small_disk / "tel", extra="bus_log = true\n")
    try:
        for _ in range(250):  # fills up: the bus log takes about 10 kB a period
            rig.period()
        full = rig.svc.telemetry.fault()
        filler.unlink()  # space again
        for _ in range(200):
            rig.period()
            time.sleep(0.002)  # the writer retries on the wall clock (retry_s 0.05)
        assert rig.thread.is_alive() and rig.error is None
    finally:
        rig.stop()
    assert full, "the disk was full: a telemetry fault"
    lines = [
        x for p in (small_disk / "tel").rglob("ticks.jsonl") for x in p.read_text().split("\n")
    ]
    assert lines[-1] == "" and all(json.loads(x) for x in lines[:-1]), "whole lines only"
    ticks = [json.loads(x) for x in lines[:-1]]
    late = [t for t in ticks if t["t"] >= ticks[-1]["t"] - 1.0]
    assert late and not any(f.startswith("telemetry") for t in late for f in t["faults"])
    assert any(f.startswith("telemetry") for t in ticks for f in t["faults"])


# --- a hung disk ------------------------------------------------------------------------------


def test_sigterm_ends_the_service_within_two_seconds_with_its_disk_hung(tmp_path):
    """Every file operation under the telemetry directory blocks for ever from 2.5 s on (a
    frozen filesystem): SIGTERM used to take 15 s and more (the summary was written on the main
    thread)."""
    tel = tmp_path / "tel"
    cfg = _config(tmp_path, tel)
    script = textwrap.dedent(
        f"""
        import builtins, io, os, threading
        TEL = {str(tel)!r}
        frozen = threading.Event()
        threading.Timer(2.5, frozen.set).start()
        fds = set()
        def hang():
            threading.Event().wait()
        def under(path):
            try:
                return str(os.fspath(path)).startswith(TEL)
            except TypeError:
                return False
        real = dict(open=builtins.open, os_open=os.open, write=os.write, mkdir=os.mkdir,
                    replace=os.replace, symlink=os.symlink, ftruncate=os.ftruncate)
        def guard(name, path_arg=True):
            f = real[name]
            def wrapped(*a, **k):
                if frozen.is_set() and (under(a[0]) if path_arg else a[0] in fds):
                    hang()
                out = f(*a, **k)
                if name == "os_open" and under(a[0]):
                    fds.add(out)
                return out
            return wrapped
        builtins.open = io.open = guard("open")
        os.open, os.mkdir = guard("os_open"), guard("mkdir")
        os.replace, os.symlink = guard("replace"), guard("symlink")
        os.write, os.ftruncate = guard("write", False), guard("ftruncate", False)
        """
    ) + _daemon(cfg)
    proc = _start(script)
    time.sleep(3.5)  # running; its disk hung a second ago
    assert proc.poll() is None, proc.communicate()
    _, took = _stop(proc, timeout=30.0)
    assert took < 2.0, f"SIGTERM took {took:.1f} s"
