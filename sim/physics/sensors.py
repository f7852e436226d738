"""The 24 spool modules' sensors, produced the way the robot's modules would (no ground truth).

Module c drives cable c and sits on end cap ``topology().cable_module_node[c]`` (two per cap; see
``docs/numbering.md``). Its frame is the bar's body frame turned about the bar axis by 0 (first
module on that cap) or 90 degrees (second), located at the cap. Each module reports:

* encoder: spool angle, rad, from the *true* spool model of that module (``SpoolParams``), plus
  noise;
* accelerometer: specific force (a - g) at the cap in the module frame, m/s^2, plus bias and
  noise; the acceleration is the mean over the last ``imu_window`` physics steps (an anti-alias
  filter), so contact impulses do not alias into single samples;
* gyro: the bar's angular velocity in the module frame, rad/s, plus bias and noise.

Biases are drawn once per reset from the noise parameters' bias sigmas.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.robot.orientation import rot_z
from onboard.robot.topology import topology
from onboard.sensing import module_mounts as onboard_mounts
from onboard.spool import SpoolParams


@dataclass(frozen=True)
class NoiseParams:
    encoder_sigma_rad: float = 0.002
    accel_sigma_m_s2: float = 0.05
    gyro_sigma_rad_s: float = 0.005
    accel_bias_sigma_m_s2: float = 0.05
    gyro_bias_sigma_rad_s: float = 0.002

    @classmethod
    def none(cls) -> NoiseParams:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, eq=False)
class SensorFrame:
    """One reading of all 24 modules.

    Attributes:
        time_s: simulated time.
        encoder_rad: ``[24]`` spool angles.
        accel_m_s2: ``[24, 3]`` specific force in each module frame.
        gyro_rad_s: ``[24, 3]`` angular rate in each module frame.
    """

    time_s: float
    encoder_rad: np.ndarray
    accel_m_s2: np.ndarray
    gyro_rad_s: np.ndarray


def mount_errors(rng: np.random.Generator, clocking_deg: float, tilt_deg: float) -> np.ndarray:
    """``[24, 3, 3]`` per-module mounting errors (module-as-mounted in module-as-designed): a
    turn about the bar axis (module z) uniform in +-``clocking_deg`` -- how far an end cap's
    module can be clocked at assembly -- then a tilt of up to ``tilt_deg`` about a random
    horizontal axis."""
    from onboard.robot.orientation import rotvecs_to_matrices

    out = np.zeros((24, 3, 3))
    for m in range(24):
        a = np.radians(rng.uniform(-clocking_deg, clocking_deg))
        axis = np.array([*rng.normal(size=2), 0.0])
        axis /= np.linalg.norm(axis)
        tilt = axis * np.radians(rng.uniform(0.0, tilt_deg))
        out[m] = rot_z(a) @ rotvecs_to_matrices(tilt[None])[0]
    return out


def module_mounts() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bar ``[24]``, end sign ``[24]`` (-1 first node, +1 second), module-in-body rotation
    ``[24, 3, 3]``): the mounting the onboard fusion assumes (``onboard.sensing.module_mounts``)."""
    bar, rot = onboard_mounts()
    sign = np.where(topology().cable_module_node % 2 == 0, -1.0, 1.0)
    return bar, sign, rot


class SensorModel:
    """Turns the simulator's state into module readings."""

    def __init__(
        self,
        spools: SpoolParams,
        noise: NoiseParams,
        gravity_m_s2: float,
        mount_error: np.ndarray | None = None,
    ) -> None:
        self.spools = spools
        self.noise = noise
        self.gravity = np.array([0.0, 0.0, -gravity_m_s2])
        self.bar, self.sign, self.mount = module_mounts()
        if mount_error is not None:  # this robot's modules as actually mounted
            self.mount = self.mount @ np.asarray(mount_error, dtype=np.float64)
        self.accel_bias = np.zeros((24, 3))
        self.gyro_bias = np.zeros((24, 3))

    def reset(self, rng: np.random.Generator) -> None:
        self.accel_bias = rng.normal(scale=self.noise.accel_bias_sigma_m_s2, size=(24, 3))
        self.gyro_bias = rng.normal(scale=self.noise.gyro_bias_sigma_rad_s, size=(24, 3))

    def read(
        self,
        time_s: float,
        rest_length_m: np.ndarray,
        bar_rot: np.ndarray,
        bar_omega: np.ndarray,
        node_acc: np.ndarray,
        rng: np.random.Generator,
    ) -> SensorFrame:
        """Readings from the rest lengths ``[24]``, bar rotations ``[6, 3, 3]``, bar angular
        velocities ``[6, 3]`` (world) and filtered node accelerations ``[12, 3]`` (world)."""
        n = self.noise
        node = 2 * self.bar + (self.sign > 0)
        r_mod = bar_rot[self.bar] @ self.mount  # module -> world, [24, 3, 3]
        f_world = node_acc[node] - self.gravity
        accel = np.einsum("mji,mj->mi", r_mod, f_world) + self.accel_bias
        gyro = np.einsum("mji,mj->mi", r_mod, bar_omega[self.bar]) + self.gyro_bias
        enc = self.spools.angle(rest_length_m)
        if n.encoder_sigma_rad:
            enc = enc + rng.normal(scale=n.encoder_sigma_rad, size=24)
        if n.accel_sigma_m_s2:
            accel = accel + rng.normal(scale=n.accel_sigma_m_s2, size=(24, 3))
        if n.gyro_sigma_rad_s:
            gyro = gyro + rng.normal(scale=n.gyro_sigma_rad_s, size=(24, 3))
        return SensorFrame(time_s, enc, accel, gyro)
