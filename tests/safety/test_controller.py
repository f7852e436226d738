"""The controller's update on its own: faults, safe hold and the latches, with a sensor table
filled by hand (no bus, no simulator)."""

from __future__ import annotations

import numpy as np

from onboard.calibration_file import load_calibration
from onboard.constants import Status
from onboard.controller import STATE_ESTOP, STATE_HOLD, STATE_RUN, Controller, TickInput
from onboard.safety import Bounds, Fault, FaultKind
from onboard.sensing import SensorTable
from tests.safety.rig import B, nominal_encoders, shipped_bundle

BOUNDS = Bounds.for_robot(B, 0.25, 0.75, 0.05)


def _controller(bundle: bool = True) -> Controller:
    c = Controller(
        BOUNDS,
        0.02,
        rate_m_s=0.08,
        stale_s=0.1,
        resume_ticks=5,
        deadline_miss_periods=2.0,
        heading_rad=0.0,
        debounce=3,
    )
    c.set_calibration(load_calibration(None))
    if bundle:
        c.set_bundle(shipped_bundle())
    return c


def _fresh(table: SensorTable, t: float, encoders: np.ndarray | None = None) -> None:
    table.encoder_rad[:] = nominal_encoders() if encoders is None else encoders
    table.accel[:] = [0.0, 0.0, 9.81]
    table.state_time[:] = table.accel_time[:] = table.gyro_time[:] = t
    table.invalid_now[:] = False
    table.status[:] = int(Status.MOTOR_ENABLED)  # the modules follow the commands


def _run(c: Controller, table: SensorTable, ticks: range, **inp):
    out = None
    for k in ticks:
        _fresh(table, 0.02 * k)
        out = c.update(TickInput(t=0.02 * k, control=k % 5 == 0, **inp), table)
    return out


def test_healthy_data_runs_and_report_only_faults_do_not_hold():
    c, table = _controller(), SensorTable()
    out = _run(c, table, range(40))
    assert not out.hold and out.state == STATE_RUN
    tel = Fault(FaultKind.TELEMETRY, detail="disk full")
    out = _run(c, table, range(40, 60), report_faults=(tel,))
    assert not out.hold and tel in out.faults


def test_a_foreign_command_latches_until_the_operator_releases_it():
    c, table = _controller(), SensorTable()
    _run(c, table, range(30))
    table.note_foreign(0x080)
    out = _run(c, table, range(30, 200))
    assert out.hold and out.estop and out.state == STATE_ESTOP
    assert any(f.kind is FaultKind.FOREIGN_COMMAND and "0x080" in f.detail for f in out.faults)
    _run(c, table, range(200, 201), operator_release=True)
    out = _run(c, table, range(201, 240))
    assert not out.hold and not out.estop


def test_a_late_tick_is_a_fault_and_a_missing_calibration_holds():
    c, table = _controller(), SensorTable()
    _run(c, table, range(30))
    out = _run(c, table, range(30, 31), late_s=0.05)
    assert out.hold and any(f.kind is FaultKind.DEADLINE for f in out.faults)
    c2 = Controller(
        BOUNDS,
        0.02,
        rate_m_s=0.08,
        stale_s=0.1,
        resume_ticks=5,
        deadline_miss_periods=2.0,
        heading_rad=0.0,
        debounce=3,
    )
    out = _run(c2, table, range(10))
    assert out.hold and out.state == STATE_HOLD and out.measured_m is None


def test_an_error_inside_the_update_is_an_internal_fault_not_an_exception(monkeypatch):
    c, table = _controller(), SensorTable()
    _run(c, table, range(30))

    def broken(*_a, **_k):
        raise RuntimeError("a bug")

    monkeypatch.setattr(c.policy, "step", broken)
    out = _run(c, table, range(30, 31))  # a control tick: the policy step runs
    assert out.hold and np.all(out.velocity_rad_s == 0)
    assert [f.kind for f in out.faults] == [FaultKind.INTERNAL] and "a bug" in out.faults[0].detail


def test_in_hold_the_setpoint_follows_valid_readings_within_the_bounds():
    c, table = _controller(bundle=False), SensorTable()  # no bundle: the watchdog holds
    enc = nominal_encoders(np.full(24, 1.0))
    enc[2] = nominal_encoders(np.full(24, 1.50))[2]  # beyond 0.75 b, inside the reading margin
    _fresh(table, 0.0, enc)
    out = c.update(TickInput(t=0.0, control=True, file_faults=(Fault(FaultKind.BUNDLE),)), table)
    assert out.hold
    assert np.isclose(out.setpoint_m[2], BOUNDS.hi_m) and np.allclose(out.setpoint_m[3], 1.0)
    enc[3] = 390.0  # impossible: keeps its last setpoint
    _fresh(table, 0.02, enc)
    out = c.update(TickInput(t=0.02, control=False), table)
    assert out.hold and np.isclose(out.setpoint_m[3], 1.0)
    assert any(f.kind is FaultKind.INVALID and 3 in f.modules for f in out.faults)
