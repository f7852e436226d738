"""Telemetry: one directory per run, nothing on the control path that can block or raise."""

from __future__ import annotations

import json
import threading
import time

import numpy as np

from onboard import telemetry as tel
from onboard.telemetry import Telemetry, latest_run, run_dirs


def _write(root, n=3, bus_log=True):
    t = Telemetry(root, bus_log, channel="can0", run_info={"who": "test"}, epoch_s=1_766_000_000.0)
    for k in range(n):
        t.frame(0.02 * k, 0x100 + k, bytes([k] * 8), 0, True)
        t.line({"t": 0.1 * k, "tick": k, "x": np.array([1.23456789, np.nan])})
        t.flush()
    assert t.close(2.0)
    return t


def test_every_run_gets_its_own_directory_and_latest_points_at_it(tmp_path):
    _write(tmp_path)
    _write(tmp_path)
    runs = run_dirs(tmp_path)
    assert [r.name for r in runs] == ["run-0001", "run-0002"]
    assert latest_run(tmp_path) == runs[-1]
    assert (tmp_path / "latest").resolve() == runs[-1].resolve()
    for r in runs:
        lines = [json.loads(x) for x in (r / "ticks.jsonl").read_text().splitlines()]
        assert [x["tick"] for x in lines] == [0, 1, 2]
        assert lines[0]["x"] == [1.2346, None]  # rounded; NaN is not JSON
        assert json.loads((r / "run.json").read_text())["who"] == "test"
        log = (r / "bus.log").read_text().splitlines()
        assert log[1] == "(1766000000.020000) can0 101#0101010101010101 R"  # epoch + clock
        assert json.loads((r / "run.json").read_text())["clock_epoch_unix_s"] == 1_766_000_000.0


def test_the_bus_log_replays_with_python_can(tmp_path):
    import can

    _write(tmp_path, n=5)
    frames = list(can.LogReader(str(latest_run(tmp_path) / "bus.log")))
    assert [f.arbitration_id for f in frames] == [0x100 + k for k in range(5)]
    assert all(f.is_rx for f in frames)


def test_an_unusable_directory_is_a_fault_and_nothing_raises(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    t = Telemetry(blocker / "telemetry", True, retry_s=0.05)
    for k in range(50):
        t.line({"tick": k})
        t.frame(0.0, 1, b"", 0, False)
        t.flush()
    time.sleep(0.3)
    assert t.fault() and "cannot open" in t.fault()
    assert t.dropped_records > 0 and t.faults > 0
    assert t.close(2.0)


def test_a_stuck_writer_is_a_fault_the_queue_is_bounded_and_close_gives_up(tmp_path, monkeypatch):
    monkeypatch.setattr(tel, "QUEUE_ITEMS", 100)
    monkeypatch.setattr(tel, "STUCK_S", 0.2)
    gate = threading.Event()
    t = Telemetry(tmp_path, True)
    monkeypatch.setattr(tel, "candump_line", lambda *a: gate.wait() and "")
    t.frame(0.0, 1, b"", 0, True)
    t.flush()  # the writer is now stuck in this frame
    time.sleep(0.1)
    t0 = time.monotonic()
    for k in range(500):
        t.line({"tick": k})
    assert time.monotonic() - t0 < 0.5, "the control path must not wait for the writer"
    assert t.dropped_records >= 390
    time.sleep(0.3)
    assert "stuck" in t.fault() or "dropped" in t.fault()
    t0 = time.monotonic()
    assert not t.close(0.3)
    assert time.monotonic() - t0 < 1.0
    gate.set()
