"""Decides, every PID tick, whether the robot may move or must be in safe hold.

Safe hold: every motor commanded to hold (motor off, brake on), the commanded lengths frozen at
the measured ones. Faults: a module's data stale or invalid, module fault bits, e-stop, a missing
or corrupt bundle or calibration, a failing bus, a policy failure, a badly missed deadline. The
robot resumes after ``resume_ticks`` healthy ticks in a row (e-stop: only after it is released).
"""

from __future__ import annotations

import numpy as np

from onboard.sensing import SensorTable

FAULT_BITS = 0b1110  # overcurrent, encoder, imu


class Watchdog:
    def __init__(self, stale_s: float, resume_ticks: int) -> None:
        self.stale_s = stale_s
        self.resume_ticks = resume_ticks
        self.healthy_run = 0
        self.holding = True  # start in hold until everything is healthy
        self.faults: list[str] = []
        self.hold_events = 0

    def sensor_faults(self, table: SensorTable, now: float) -> list[str]:
        f = []
        stale = np.flatnonzero(now - table.state_time > self.stale_s)
        if stale.size:
            f.append("stale:" + ",".join(map(str, stale)))
        imu_stale = np.flatnonzero(
            (now - table.accel_time > 3 * self.stale_s) | (now - table.gyro_time > 3 * self.stale_s)
        )
        if imu_stale.size:
            f.append("imu_stale:" + ",".join(map(str, imu_stale)))
        bad = np.flatnonzero(table.invalid_now)
        if bad.size:
            f.append("invalid:" + ",".join(map(str, bad)))
        faulted = np.flatnonzero(table.status & FAULT_BITS)
        if faulted.size:
            f.append("module_fault:" + ",".join(map(str, faulted)))
        if table.estop_active:
            f.append("estop")
        return f

    def update(self, faults: list[str]) -> bool:
        """Returns True when the robot must hold this tick."""
        self.faults = faults
        if faults:
            if not self.holding:
                self.hold_events += 1
            self.holding = True
            self.healthy_run = 0
            return True
        self.healthy_run += 1
        if self.holding and self.healthy_run >= self.resume_ticks:
            self.holding = False
        return self.holding
