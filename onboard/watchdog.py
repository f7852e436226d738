"""Decides, every PID tick, whether the robot may move or must be in safe hold.

Safe hold: every motor commanded to hold (motor off, brake on), the commanded lengths frozen at
the measured ones (within the bounds). Faults (``onboard.safety.FaultKind``): a module's data
stale or invalid, module fault bits, an e-stop, a foreign command, a missing or corrupt bundle or
calibration, a policy failure, a badly missed deadline. The robot resumes after
``resume_ticks`` healthy ticks in a row (an e-stop: only after it is released). Report-only
faults (telemetry, a failed send) never hold.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from onboard.constants import FAULT_BITS, Status
from onboard.safety import Fault, FaultKind, modules_where
from onboard.sensing import SensorTable

# the modules' own state (their STATE status bits) as faults, with what the operator should know
MODULE_STATUS_FAULTS = (
    (
        int(Status.ESTOP_LATCHED),
        FaultKind.MODULE_ESTOP,
        "the modules latched an e-stop (a node's, a second commander's, or from an earlier run); "
        "the operator's release (SIGUSR2) clears it",
    ),
    (
        int(Status.HEARTBEAT_LOST),
        FaultKind.MODULE_HEARTBEAT_LOST,
        "the modules do not follow this run's heartbeat (yet)",
    ),
    (
        int(Status.COMMAND_REJECTED),
        FaultKind.COMMAND_REJECTED,
        "the modules rejected a commanding frame (bad CRC, repeat or out of sequence)",
    ),
)


class Watchdog:
    def __init__(self, stale_s: float, resume_ticks: int) -> None:
        self.stale_s = stale_s
        self.resume_ticks = resume_ticks
        self.healthy_run = 0
        self.holding = True  # start in hold until everything is healthy
        self.faults: tuple[Fault, ...] = ()
        self.hold_events = 0

    def sensor_faults(self, table: SensorTable, now: float) -> list[Fault]:
        f = []
        stale = now - table.state_time > self.stale_s
        if stale.any():
            f.append(Fault(FaultKind.STALE, modules_where(stale)))
        imu_stale = (now - table.accel_time > 3 * self.stale_s) | (
            now - table.gyro_time > 3 * self.stale_s
        )
        if imu_stale.any():
            f.append(Fault(FaultKind.IMU_STALE, modules_where(imu_stale)))
        if table.invalid_now.any():
            f.append(Fault(FaultKind.INVALID, modules_where(table.invalid_now)))
        ored = int(np.bitwise_or.reduce(table.status))  # every bit any module reports
        if ored & FAULT_BITS:
            faulted = (table.status & FAULT_BITS) != 0
            f.append(Fault(FaultKind.MODULE_FAULT, modules_where(faulted)))
        for bit, kind, why in MODULE_STATUS_FAULTS:
            if ored & bit:
                f.append(Fault(kind, modules_where((table.status & bit) != 0), why))
        if table.estop_sources:
            f.append(Fault(FaultKind.ESTOP, tuple(sorted(table.estop_sources))))
        return f

    def update(self, faults: Sequence[Fault]) -> bool:
        """Returns True when the robot must hold this tick."""
        self.faults = tuple(faults)
        if any(f.holds for f in faults):
            if not self.holding:
                self.hold_events += 1
            self.holding = True
            self.healthy_run = 0
            return True
        self.healthy_run += 1
        if self.holding and self.healthy_run >= self.resume_ticks:
            self.holding = False
        return self.holding


def sensors_ok(faults: Sequence[Fault]) -> bool:
    """No fault that makes the sensor data unusable for fusion."""
    bad = (FaultKind.STALE, FaultKind.IMU_STALE, FaultKind.INVALID)
    return not any(f.kind in bad for f in faults)
