"""The service knows what the modules are doing (``docs/safety.md``, "The modules' own state"):
a stop it did not order (a malformed e-stop frame the modules latch, a latch kept from the
previous run) holds the service too, its setpoints follow the measured lengths while the modules
are stopped, and the release resumes without a lurch. And sensor readings no SBv2 can produce
are rejected."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from onboard.constants import ID_ESTOP, ID_MOTOR_CMD, N_MOTOR_FRAMES, VELOCITY_SCALE
from tests.safety.attackers import frame
from tests.safety.rig import Rig, hil, record_services, telemetry_ticks

PERIOD_S = 0.02
# the largest spool speed the service commands in normal running: 23.0 rad/s over a 30 s HIL run
# with the shipped QuickStep bundle, Normal system (14.1 in its first 5 s; the safety log)
PEAK_RAD_S = 23.0


class _Watch:
    """``on_period``: runs ``act(robot, service)`` once per period and records the largest
    spool speed the service commands in each period (its MOTOR_CMD frames, HOLD excluded)."""

    def __init__(self, act: Any, services: list[Any]) -> None:
        self.act, self.services = act, services
        self.speed: dict[int, float] = {}
        self.wrapped = False

    def __call__(self, robot: Any) -> None:
        if not self.wrapped:
            self.wrapped = True
            take = robot.take

            def watching_take(msg: Any) -> bool:
                fid, data = int(msg.arbitration_id), bytes(msg.data)
                if ID_MOTOR_CMD <= fid < ID_MOTOR_CMD + N_MOTOR_FRAMES and len(data) == 8:
                    raw = np.frombuffer(data[:6], "<i2").astype(float)
                    v = np.abs(raw[raw != -0x8000]) * VELOCITY_SCALE
                    k = robot.period
                    self.speed[k] = max(self.speed.get(k, 0.0), float(v.max(initial=0.0)))
                return take(msg)

            robot.take = watching_take
        self.act(robot, self.services[0] if self.services else None)

    def peak(self, t0: float, t1: float) -> float:
        ks = range(round(t0 / PERIOD_S), round(t1 / PERIOD_S))
        return max((self.speed.get(k, 0.0) for k in ks), default=0.0)


def _hil(tmp_path: Path, act: Any, seconds: float, monkeypatch: Any) -> _Watch:
    watch = _Watch(act, record_services(monkeypatch))
    hil(tmp_path, watch, seconds)
    return watch


def _setpoint_gap_m(ticks: list[dict[str, Any]], t0: float, t1: float) -> float:
    gaps = [
        np.abs(np.array(t["setpoint_m"], float) - np.array(t["measured_m"], float)).max()
        for t in ticks
        if t0 <= t["t"] < t1 and t["setpoint_m"] is not None and t["measured_m"] is not None
    ]
    assert gaps, (t0, t1)
    return float(max(gaps))


def test_a_malformed_estop_the_modules_latch_holds_the_service_and_resumes_smoothly(
    tmp_path, monkeypatch
):
    """An ESTOP frame of two bytes: the firmware latched it and the service threw it away, so
    the service ran on (setpoints 25 cm from the stopped cables) and, released, commanded
    34 rad/s to catch up."""

    def act(robot: Any, svc: Any) -> None:
        if robot.period == round(2.0 / PERIOD_S):
            msg = frame(ID_ESTOP, bytes([1, 7]))
            robot.bus.send(msg)
            robot.take(msg)
        if robot.period == round(4.0 / PERIOD_S):
            svc.operator_release()

    watch = _hil(tmp_path, act, 7.0, monkeypatch)
    ticks = telemetry_ticks(tmp_path / "telemetry")
    assert all(t["hold"] for t in ticks if 2.1 <= t["t"] < 4.0), "the service holds too"
    gap = _setpoint_gap_m(ticks, 2.1, 4.0)
    assert gap <= 0.02, f"setpoint {100 * gap:.1f} cm from a stopped module's measured length"
    assert any(not t["hold"] for t in ticks if t["t"] >= 5.0), "released: it runs again"
    after = watch.peak(4.0, 7.0)
    assert after <= PEAK_RAD_S, f"{after:.1f} rad/s after the release"


def test_a_latch_kept_from_the_previous_run_holds_the_new_service(tmp_path, monkeypatch):
    """The modules still hold the previous service's e-stop when a new one starts: it used to
    show RUN with no fault while its setpoints drifted (57 cm) from the stopped cables."""

    def act(robot: Any, svc: Any) -> None:
        if robot.period == 0:
            robot.firmware.estop_sources.add(1)  # latched before this run started
        if robot.period == round(3.0 / PERIOD_S):
            svc.operator_release()

    watch = _hil(tmp_path, act, 6.0, monkeypatch)
    ticks = telemetry_ticks(tmp_path / "telemetry")
    latched = [t for t in ticks if 0.5 <= t["t"] < 3.0]
    assert latched and all(
        t["hold"] and any(f.startswith("module_estop") for f in t["faults"]) for t in latched
    )
    gap = _setpoint_gap_m(ticks, 0.5, 3.0)
    assert gap <= 0.02, f"setpoint {100 * gap:.1f} cm from a stopped module's measured length"
    assert any(not t["hold"] for t in ticks if t["t"] >= 4.0), "released: it runs"
    after = watch.peak(3.0, 6.0)
    assert after <= PEAK_RAD_S, f"{after:.1f} rad/s after the release"


def test_a_gyro_rate_no_rolling_superball_reaches_is_rejected_and_holds(tmp_path):
    """31 rad/s across a bar (its end would move at 30 m/s) was taken as a reading."""
    rig = Rig(tmp_path)
    broken = np.zeros((24, 3))
    broken[5] = [31.0, -31.0, 0.0]
    try:
        rig.run(60)
        rig.run(60, gyro=broken)
    finally:
        rig.stop()
    ticks = [t for t in rig.ticks() if t["t"] >= 1.6]
    assert ticks and all(t["hold"] for t in ticks)
    assert all(any(f.split(":")[0] in ("imu_stale", "invalid") for f in t["faults"]) for t in ticks)
    assert rig.svc.io.rejected_values >= 25


def _calibration_with(path: Path, module: int, delta_m: float) -> None:
    from importlib import resources

    text = resources.files("onboard.data").joinpath("calibration-nominal.toml").read_text()
    parts = text.split("[[spool]]")
    key = "length_at_zero_m = "
    head, _, rest = parts[module + 1].partition(key)
    value, _, tail = rest.partition("\n")
    parts[module + 1] = f"{head}{key}{float(value) + delta_m:.7g}\n{tail}"
    path.write_text("[[spool]]".join(parts))


@pytest.mark.parametrize(("delta_m", "holds"), [(0.10, True), (0.005, False)])
def test_a_calibration_that_moves_resting_cables_holds_until_the_operator_accepts_it(
    tmp_path, delta_m, holds
):
    """``length_at_zero_m`` 10 cm off on one spool passed every check and ran, its bounds
    enforced on a cable 10 cm away from the real one. A wizard's refinement of a few mm runs."""
    calib, tel = tmp_path / "calibration.toml", tmp_path / "tel"
    _calibration_with(calib, 3, 0.0)
    first = Rig(tmp_path, calibration=calib, telemetry_dir=tel)
    try:
        first.run(60)  # the robot at rest; its spools' state is kept for the next start
    finally:
        first.stop()
    _calibration_with(calib, 3, delta_m)  # then the file changes; the spools did not turn
    rig = Rig(tmp_path, calibration=calib, telemetry_dir=tel)
    try:
        rig.run(60)
        held = rig.ticks()[-1]
        rig.svc.operator_release()  # the operator checked it and accepts it
        rig.run(60)
    finally:
        rig.stop()
    changed = [f for f in held["faults"] if f.startswith("calibration_changed")]
    if holds:
        assert held["hold"] and changed == ["calibration_changed:3"], held["faults"]
        assert "+10.0 cm" in held["fault_detail"]["calibration_changed:3"]
    else:
        assert not held["hold"] and not changed, held["faults"]
    assert not rig.ticks()[-1]["hold"], "accepted: it runs"


def test_the_last_state_check_skips_spools_that_turned_and_torn_files(tmp_path):
    from onboard.last_state import FILE, LastState, changed_spools, read_last_state

    last = LastState(np.zeros(24), np.full(24, 1.0), "nominal")
    enc, rest = np.zeros(24), np.full(24, 1.0)
    enc[4], rest[4] = 1.0, 1.5  # spool 4 turned: nothing is known of it
    rest[7] = 1.03  # spool 7 did not turn, and its length moved 3 cm
    assert changed_spools(last, enc, rest) == {7: pytest.approx(0.03)}
    (tmp_path / FILE).write_text(json.dumps(last.to_json()))
    again = read_last_state(tmp_path)
    assert again is not None and np.allclose(again.rest_length_m, 1.0)
    (tmp_path / FILE).write_text(json.dumps(last.to_json())[:50])  # torn
    assert read_last_state(tmp_path) is None
    assert read_last_state(tmp_path / "missing") is None
