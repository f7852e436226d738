"""Per-module sensor state from decoded frames, and sensor fusion for the controller.

``SensorTable`` keeps the latest value and bus timestamp of every module's encoder, motor
velocity, status, accelerometer and gyro, rejecting implausible values (counted, never raised);
the e-stop latches of the bus's nodes (``onboard.bus.estop``, the modules' own rule: only the
node that latched one releases it, or the operator, ``docs/safety.md``); and the commanding
frames the service did not send.
``fuse`` turns it into what the policy path needs: rest lengths through the calibrated spool model,
per-bar "up" direction and angular velocity in each bar's body frame, and classifier features.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from onboard.bus.codec import Decoded
from onboard.bus.estop import EstopEvent, EstopLatches
from onboard.constants import N_MODULES
from onboard.features import GravityFilter
from onboard.spool import SpoolParams

N = N_MODULES  # cables, one module each
ENCODER_RANGE_RAD = (-50.0, 400.0)
ACCEL_MAX = 65.0  # the accelerometer's range: a bar end striking the ground saturates it
GYRO_MAX = 32.0  # the gyro's range
# A bar of SBv2 cannot tumble faster than this (about an axis across it, the module's x and y):
# a bar falling flat from the robot's full height (1.5 m) strikes the ground with its end at
# sqrt(2 g h) = 5.4 m/s, 5.6 rad/s over half a bar; the simulated robot rolling with the Fast
# system's QuickStep on Flat and Rough reached 2.9 rad/s (results/safety/README.md). A reading
# above it is a broken sensor, rejected and counted. (About the bar's own axis the simulator's
# bars spin at up to 31 rad/s, a limit of its roll model, so that axis keeps the sensor's range.)
GYRO_TRANSVERSE_MAX = 10.0


def module_mounts() -> tuple[np.ndarray, np.ndarray]:
    """(bar of each module ``[24]``, module-to-bar-body rotation ``[24, 3, 3]``).

    Module c sits on end cap ``cable_module_node[c]``; its frame is the bar frame turned about
    the bar axis by 0 (first module on that cap) or 90 degrees (second). The simulator's modules
    use this same function.
    """
    from onboard.robot.topology import topology

    node = topology().cable_module_node
    rot = np.zeros((N, 3, 3))
    seen: dict[int, int] = {}
    for c in range(N):
        k = seen.get(int(node[c]), 0)
        seen[int(node[c])] = k + 1
        a = 0.5 * np.pi * k
        rot[c] = [[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]
    return node // 2, rot


@dataclass(frozen=True)
class Rejected:
    """Why ``SensorTable.update`` refused a frame's values."""

    module: int
    what: str
    saturated: bool = False  # an IMU reading at full scale: a bar end striking the ground

    def __str__(self) -> str:
        return f"module {self.module}: {self.what}"


@dataclass
class SensorTable:
    encoder_rad: np.ndarray = field(default_factory=lambda: np.zeros(N))
    motor_vel_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(N))
    status: np.ndarray = field(default_factory=lambda: np.zeros(N, dtype=np.int64))
    accel: np.ndarray = field(default_factory=lambda: np.zeros((N, 3)))
    gyro: np.ndarray = field(default_factory=lambda: np.zeros((N, 3)))
    state_time: np.ndarray = field(default_factory=lambda: np.full(N, -np.inf))
    accel_time: np.ndarray = field(default_factory=lambda: np.full(N, -np.inf))
    gyro_time: np.ndarray = field(default_factory=lambda: np.full(N, -np.inf))
    invalid: np.ndarray = field(default_factory=lambda: np.zeros(N, dtype=np.int64))
    invalid_now: np.ndarray = field(default_factory=lambda: np.zeros(N, dtype=bool))
    estops: EstopLatches = field(default_factory=EstopLatches)  # the bus's e-stop latches
    foreign_frames: int = 0  # frames the modules would act on that the service did not send
    foreign_ids: set[int] = field(default_factory=set)

    @property
    def estop_sources(self) -> set[int]:
        """The nodes whose e-stop is latched (``onboard.bus.estop.MALFORMED``: a malformed one)."""
        return self.estops.sources

    @property
    def estop_active(self) -> bool:
        return bool(self.estops)

    def reports(self, bit: int) -> bool:
        """Whether any module's last STATE has status ``bit`` set (``onboard.constants.Status``)."""
        return bool(int(np.bitwise_or.reduce(self.status)) & bit)

    def note_foreign(self, arbitration_id: int) -> None:
        """A frame only the service may send, that the modules would act on."""
        self.foreign_frames += 1
        if len(self.foreign_ids) < 64:
            self.foreign_ids.add(arbitration_id)

    def release_estops(self) -> None:
        """The operator's release (``Service``, once the controller allows it): clear the
        latches."""
        self.estops.clear()

    def take_readings(self, encoder_rad: np.ndarray, accel: np.ndarray, gyro: np.ndarray) -> None:
        """All modules' readings at once, already decoded (the simulator's sensors in
        ``toolchain.onboard_eval``; the robot's come frame by frame through ``update``)."""
        self.encoder_rad[:] = encoder_rad
        self.accel[:] = accel
        self.gyro[:] = gyro

    def estop_frame(self, data: bytes, nonce: int | None) -> EstopEvent:
        """An ESTOP frame's payload, taken as the modules take it (``EstopLatches``) under the
        service's run ``nonce``."""
        return self.estops.take(data, nonce)

    def update(self, d: Decoded, t: float) -> Rejected | None:
        """Take one decoded frame received at time ``t`` (the clock's time base); says why when
        its values are rejected. ESTOP frames go through ``estop`` (the caller has the raw bytes
        for their CRC)."""
        m, v = d.module, d.values
        if d.kind == "state":
            ang = v["encoder_angle"]
            if not ENCODER_RANGE_RAD[0] <= ang <= ENCODER_RANGE_RAD[1]:
                self.invalid[m] += 1
                self.invalid_now[m] = True
                return Rejected(m, f"encoder angle {ang:.1f} rad out of range")
            self.encoder_rad[m] = ang
            self.motor_vel_rad_s[m] = v["motor_velocity"]
            self.status[m] = int(v["status"])
            self.state_time[m] = t
            self.invalid_now[m] = False
        elif d.kind == "accel":
            a = np.array([v["ax"], v["ay"], v["az"]])
            if np.max(np.abs(a)) >= ACCEL_MAX:  # saturated: an impact or a broken sensor
                self.invalid[m] += 1
                return Rejected(m, "accelerometer saturated", saturated=True)
            self.accel[m] = a
            self.accel_time[m] = t
        elif d.kind == "gyro":
            w = np.array([v["gx"], v["gy"], v["gz"]])
            if np.max(np.abs(w)) >= GYRO_MAX:
                self.invalid[m] += 1
                return Rejected(m, "gyro saturated", saturated=True)
            if math.hypot(w[0], w[1]) > GYRO_TRANSVERSE_MAX:
                self.invalid[m] += 1
                return Rejected(m, f"gyro {math.hypot(w[0], w[1]):.1f} rad/s across the bar")
            self.gyro[m] = w
            self.gyro_time[m] = t
        return None


@dataclass(frozen=True, eq=False)
class Fused:
    rest_length_m: np.ndarray  # [24]
    bar_up_body: np.ndarray  # [6, 3] unit "up" (specific force direction) in each bar's body frame
    bar_omega_body: np.ndarray  # [6, 3] rad/s in each bar's body frame
    features: np.ndarray  # [72] classifier input


class Fusion:
    """Sensor fusion with a fixed calibration: the spool models and, when the calibration file
    has them, the modules' IMU mountings (``imu_rotation`` ``[24, 3, 3]``, reading = R @ the
    designed module's reading; ``docs/calibration.md``)."""

    def __init__(self, spools: SpoolParams, imu_rotation: np.ndarray | None = None) -> None:
        self.spools = spools
        self.bar, self.mount = module_mounts()
        if imu_rotation is not None:  # module reading -> designed module frame -> bar body
            self.mount = self.mount @ np.transpose(np.asarray(imu_rotation, float), (0, 2, 1))
        self._sum = np.zeros((6, N))  # [bar, module] = 1 where the module sits on the bar
        self._sum[self.bar, np.arange(N)] = 1.0
        self.gravity = GravityFilter()  # the classifier's features, updated every PID tick

    def track(self, s: SensorTable, dt_s: float) -> None:
        """Every sensor (PID) period: advance the classifier's gravity filter."""
        self.gravity.update(s.accel, s.gyro, dt_s)

    def fuse(self, s: SensorTable, rest_m: np.ndarray | None = None) -> Fused:
        """``rest_m``: the rest lengths of ``s``'s encoders through ``self.spools`` when the
        caller has them already (the service computes them every tick)."""
        rest = self.spools.rest_length(s.encoder_rad) if rest_m is None else rest_m
        a_body = np.einsum("mij,mj->mi", self.mount, s.accel)
        w_body = np.einsum("mij,mj->mi", self.mount, s.gyro)
        up = self._sum @ a_body  # sum over each bar's four modules
        om = self._sum @ w_body / 4.0
        n = np.linalg.norm(up, axis=1, keepdims=True)
        up = np.divide(up, n, out=np.zeros_like(up), where=n > 1e-9)
        return Fused(rest, up, om, self.gravity.features)
