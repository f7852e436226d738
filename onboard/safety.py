"""What can be wrong on the control path, as types, and the bounds every command is held to
(``docs/safety.md``).

A ``Fault`` is a kind and the modules (or nodes) it concerns; the control tick's status is the
tuple of its faults. Every kind but the report-only ones (``REPORT_ONLY``) puts the robot in
safe hold. Telemetry writes a fault as ``kind`` or ``kind:m1,m2`` (the modules), with the free
text detail beside it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np


class FaultKind(StrEnum):
    STALE = "stale"  # a module's STATE is older than limits.stale_s
    IMU_STALE = "imu_stale"  # its IMU frames are older than 3 stale_s
    INVALID = "invalid"  # an out-of-range or physically impossible reading
    MODULE_FAULT = "module_fault"  # the module reports overcurrent, encoder or IMU fault bits
    MODULE_ESTOP = "module_estop"  # the module reports an e-stop latched (status bit 4)
    MODULE_HEARTBEAT_LOST = "module_heartbeat_lost"  # it does not follow our heartbeat (bit 5)
    MODULE_DISABLED = "module_disabled"  # its motor is off while the service commands it to run
    COMMAND_REJECTED = "command_rejected"  # it rejected a commanding frame (bit 6; report only)
    CALIBRATION_CHANGED = "calibration_changed"  # resting cables moved by a new calibration
    ESTOP = "estop"  # a node on the bus latched an e-stop (modules: the sources)
    ESTOP_LOCAL = "estop_local"  # SIGUSR1 on the service
    FOREIGN_COMMAND = "foreign_command"  # a frame the modules act on that the service did not send
    DEADLINE = "deadline"  # a tick started far too late
    BUNDLE = "bundle"  # the policy bundle is missing, corrupt or made for another robot
    CALIBRATION = "calibration"  # the calibration file is missing or corrupt
    POLICY = "policy"  # the classifier or the policy failed
    INTERNAL = "internal"  # an unexpected error in the update (a bug): hold, keep running
    BUS = "bus"  # commands could not be sent (report only: the modules time out and hold)
    TELEMETRY = "telemetry"  # telemetry cannot be written (report only: never stops control)


# a rejected frame may be anyone's garbage (it moves nothing): reported, counted, never a hold,
# so that garbage on the bus cannot hold the robot (a module that stops following the service
# shows as module_disabled or module_heartbeat_lost, which hold)
REPORT_ONLY = frozenset({FaultKind.BUS, FaultKind.TELEMETRY, FaultKind.COMMAND_REJECTED})


@dataclass(frozen=True)
class Fault:
    kind: FaultKind
    modules: tuple[int, ...] = ()
    detail: str = ""

    def __str__(self) -> str:
        if not self.modules:
            return self.kind.value
        return f"{self.kind.value}:{','.join(map(str, self.modules))}"

    @property
    def holds(self) -> bool:
        return self.kind not in REPORT_ONLY


def modules_where(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.flatnonzero(mask))


@dataclass(frozen=True)
class Bounds:
    """The rest-length bounds, m, resolved for this robot: commands lie in [lo_m, hi_m]
    (``limits.rest_min_b``..``rest_max_b`` times the robot's bar length); a measured rest
    length outside [reading_lo_m, reading_hi_m] is an invalid reading, not a setpoint."""

    lo_m: float
    hi_m: float
    reading_lo_m: float
    reading_hi_m: float

    @classmethod
    def for_robot(
        cls, bar_length_m: float, rest_min_b: float, rest_max_b: float, margin_b: float
    ) -> Bounds:
        b = bar_length_m
        return cls(
            rest_min_b * b, rest_max_b * b, (rest_min_b - margin_b) * b, (rest_max_b + margin_b) * b
        )

    def clip(self, rest_m: np.ndarray) -> np.ndarray:
        """Within [lo_m, hi_m]; a non-finite value becomes the middle of the range."""
        x = np.asarray(rest_m, dtype=np.float64)
        x = np.where(np.isfinite(x), x, 0.5 * (self.lo_m + self.hi_m))
        return np.clip(x, self.lo_m, self.hi_m)

    def implausible(self, measured_m: np.ndarray) -> np.ndarray:
        """``[24]`` bool: readings that cannot be a real rest length."""
        x = np.asarray(measured_m, dtype=np.float64)
        return ~np.isfinite(x) | (x < self.reading_lo_m) | (x > self.reading_hi_m)

    def guard(self, velocity_rad_s: np.ndarray, measured_m: np.ndarray) -> np.ndarray:
        """Spool velocities with every one that would move a cable further past a bound set to 0
        (a positive spool velocity winds cable in: shortens it, ``onboard.spool``)."""
        v = np.asarray(velocity_rad_s, dtype=np.float64)
        x = np.asarray(measured_m, dtype=np.float64)
        v = np.where((x >= self.hi_m) & (v < 0), 0.0, v)
        return np.where((x <= self.lo_m) & (v > 0), 0.0, v)
