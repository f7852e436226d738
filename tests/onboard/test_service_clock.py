"""The service on the robot's monotonic clock: absolute deadlines, overruns, resync, SIGTERM-style
stop, and safe hold with no modules on the bus."""

import threading
import time

import numpy as np

from onboard.config import parse_config
from onboard.service import Service
from onboard.telemetry import latest_run


def _service(tmp_path, extra=""):
    toml = f"""
[bus]
interface = "virtual"
channel = "svc-clock-{time.monotonic_ns()}"
[files]
bundle = "{tmp_path / "missing-bundle"}"
[telemetry]
dir = "{tmp_path / "tel"}"
{extra}
"""
    return Service(parse_config(toml))


def test_runs_at_its_rate_and_holds_with_no_modules(tmp_path):
    svc = _service(tmp_path)
    th = threading.Thread(target=svc.run)
    th.start()
    time.sleep(1.0)
    svc.stop.set()
    th.join(5)
    assert not th.is_alive()
    s = svc.summary()
    assert 40 <= s["ticks"] <= 60, s  # 50 Hz for 1 s
    assert svc.watchdog.holding and any(str(f).startswith("stale") for f in svc.watchdog.faults)
    lines = (latest_run(tmp_path / "tel") / "ticks.jsonl").read_text().splitlines()
    assert 8 <= len(lines) <= 12


def test_a_long_stall_is_skipped_not_burst(tmp_path, monkeypatch):
    svc = _service(tmp_path)
    real_tick = svc.tick
    state = {"n": 0}

    def slow_tick(t):
        state["n"] += 1
        if state["n"] == 10:
            time.sleep(0.5)  # 25 periods
        real_tick(t)

    monkeypatch.setattr(svc, "tick", slow_tick)
    th = threading.Thread(target=svc.run)
    th.start()
    time.sleep(1.2)
    svc.stop.set()
    th.join(5)
    assert svc.skipped_ticks >= 20
    assert svc.summary()["ticks"] < 50
    assert np.isfinite(svc.summary()["pid_tick_p50_ms"])
