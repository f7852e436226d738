"""Bad input on the control path (issue 5): each gives a clear log line and the safe state, the
service keeps running, recovers when the input is healthy, and no telemetry line is lost."""

import json
import logging
import shutil
from pathlib import Path

import can
import numpy as np
import pytest

from onboard.bus import codec
from onboard.constants import ID_STATE
from onboard.telemetry import latest_run
from sim.hil import run_hil

BUNDLE = Path(__file__).resolve().parents[2] / "models" / "quickstep-flat-normal"


def _ticks(out: Path) -> list[dict]:
    ticks = [
        json.loads(line)
        for line in (latest_run(out / "telemetry") / "ticks.jsonl").read_text().splitlines()
    ]
    assert [t["tick"] for t in ticks] == list(range(len(ticks))), "telemetry lines lost"
    return ticks


def _window(ticks, t0, t1):
    return [t for t in ticks if t0 <= t["t"] < t1]


def _run(tmp_path, seconds, on_period, **kw):
    return run_hil(
        seconds=seconds,
        bundle=str(kw.pop("bundle", BUNDLE)),
        transport="virtual",
        out_dir=tmp_path,
        on_period=on_period,
        **kw,
    )


def test_garbage_frames_are_counted_and_ignored(tmp_path, caplog):
    rng = np.random.default_rng(0)

    def inject(robot):
        if 2.0 <= robot.time_s < 6.0:
            for _ in range(3):
                kind = rng.integers(3)
                if kind == 0:  # unknown identifier
                    msg = can.Message(
                        arbitration_id=int(rng.integers(0x600, 0x7FF)),
                        data=rng.bytes(8),
                        is_extended_id=False,
                    )
                elif kind == 1:  # a known identifier with the wrong length
                    msg = can.Message(
                        arbitration_id=ID_STATE + int(rng.integers(24)),
                        data=rng.bytes(int(rng.integers(0, 7))),
                        is_extended_id=False,
                    )
                else:  # extended-id noise
                    msg = can.Message(
                        arbitration_id=int(rng.integers(0, 2**29)),
                        data=rng.bytes(8),
                        is_extended_id=True,
                    )
                robot.bus.send(msg)

    with caplog.at_level(logging.WARNING):
        res = _run(tmp_path, 10.0, inject)
    ticks = _ticks(tmp_path)
    assert ticks[-1]["bad_frames"] > 500
    assert any("ignored frame" in r.message for r in caplog.records)
    assert not any(t["hold"] for t in _window(ticks, 3.0, 10.0)), (
        "garbage alone must not stop the robot"
    )
    assert res.distance_m > 0.3


def test_out_of_range_value_holds_then_recovers(tmp_path, caplog):
    def inject(robot):
        broken = 3.0 <= robot.time_s < 4.0  # module 3 reports an absurd encoder angle
        robot.silent = {3} if broken else set()
        if broken:
            robot.bus.send(codec.encode_state(3, 5000.0, 0.0, 1, robot.period & 0xFF))

    with caplog.at_level(logging.WARNING):
        _run(tmp_path, 12.0, inject)
    ticks = _ticks(tmp_path)
    assert any("encoder angle" in r.message for r in caplog.records)
    bad = _window(ticks, 3.05, 4.0)
    assert any(t["hold"] and any("invalid:3" in f for f in t["faults"]) for t in bad)
    assert not any(t["hold"] for t in _window(ticks, 6.0, 12.0)), "should resume"


def test_silent_module_holds_then_recovers(tmp_path, caplog):
    def inject(robot):
        robot.silent = {7} if 4.0 <= robot.time_s < 6.0 else set()

    with caplog.at_level(logging.WARNING):
        _run(tmp_path, 12.0, inject)
    ticks = _ticks(tmp_path)
    assert any("stale:7" in r.message for r in caplog.records)
    held = _window(ticks, 4.2, 6.0)
    assert held and all(
        t["hold"] and any(f.startswith("stale:7") for f in t["faults"]) for t in held
    )
    after = _window(ticks, 7.5, 12.0)
    assert after and not any(t["hold"] for t in after)


def test_bus_send_errors_do_not_crash_the_service(tmp_path, monkeypatch, caplog):
    import onboard.busio as busio

    real_open = busio.open_bus
    state = {"fail": 0}

    class Flaky:
        def __init__(self, bus):
            self.bus = bus

        def send(self, msg, timeout=None):
            state["fail"] += 1
            if 200 <= state["fail"] < 400:
                raise can.CanOperationError("transmit buffer full")
            return self.bus.send(msg, timeout)

        def __getattr__(self, name):
            return getattr(self.bus, name)

    def impatient(robot):  # the lost commands are not coming: wait 0.1 s of wall, not 2
        robot.command_timeout_s = 0.1

    monkeypatch.setattr(busio, "open_bus", lambda cfg: Flaky(real_open(cfg)))
    with caplog.at_level(logging.WARNING):
        _run(tmp_path, 8.0, impatient)
    ticks = _ticks(tmp_path)
    assert ticks[-1]["send_errors"] == 200
    assert any("send failed" in r.message for r in caplog.records)
    assert len(ticks) >= 79


@pytest.mark.parametrize("what", ["missing-bundle", "corrupt-bundle", "corrupt-calibration"])
def test_bad_files_hold_then_recover_when_fixed(tmp_path, caplog, what):
    work = tmp_path / "files"
    work.mkdir()
    bundle = work / "bundle"
    calib = work / "calibration.toml"
    from importlib import resources

    from onboard.calibration_file import load_calibration  # noqa: F401 - the nominal text below

    nominal = resources.files("onboard.data").joinpath("calibration-nominal.toml").read_text()
    calib.write_text(nominal)
    if what == "missing-bundle":
        pass
    else:
        shutil.copytree(BUNDLE, bundle)
    if what == "corrupt-bundle":
        p = bundle / "policy.onnx"
        data = bytearray(p.read_bytes())
        data[100] ^= 0xFF
        p.write_bytes(bytes(data))
    if what == "corrupt-calibration":
        calib.write_text(nominal.replace("radius_m = 0.0089", "radius_m = banana", 1))

    def fix(robot):
        if robot.period == 250:  # t = 5 s: the technician fixes it
            if bundle.exists():
                shutil.rmtree(bundle)
            shutil.copytree(BUNDLE, bundle)
            calib.write_text(nominal)

    with caplog.at_level(logging.INFO):
        _run(tmp_path / "run", 14.0, fix, bundle=bundle, calibration=str(calib), retry_s=0.05)
    ticks = _ticks(tmp_path / "run")
    key = "bundle" if "bundle" in what else "calibration"
    before = _window(ticks, 0.5, 4.9)
    assert before and all(t["hold"] and key in t["faults"] for t in before)
    assert any(
        key in r.message and "holding until it is fixed" in r.message for r in caplog.records
    )
    assert any(not t["hold"] for t in _window(ticks, 6.0, 14.0)), "should recover once fixed"


def test_estop_from_another_node_holds_until_released(tmp_path, caplog):
    def inject(robot):
        if robot.period == 200:  # t = 4 s: someone presses the e-stop
            robot.bus.send(codec.encode_estop(True, 7))
        if robot.period == 300:  # t = 6 s: released
            robot.bus.send(codec.encode_estop(False, 7, 1))  # its next counter

    with caplog.at_level(logging.WARNING):
        _run(tmp_path, 10.0, inject)
    ticks = _ticks(tmp_path)
    held = _window(ticks, 4.1, 6.0)
    assert held and all(t["hold"] and "estop:7" in t["faults"] for t in held)
    assert not any(t["hold"] for t in _window(ticks, 6.5, 10.0))
