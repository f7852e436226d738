"""One PID per spool (24, vectorised), from spool-angle error to spool velocity command.

The setpoint is the target rest length through the calibrated spool model's inverse
(``SpoolParams.angle``). Anti-windup by conditional integration: the integral only grows while the
output is not saturated in the direction of the error, and it is clamped so that ki * I alone
never exceeds the velocity limit.
"""

from __future__ import annotations

import numpy as np


class SpoolPid:
    def __init__(
        self, kp: np.ndarray, ki: np.ndarray, kd: np.ndarray, max_velocity_rad_s: np.ndarray
    ) -> None:
        self.kp, self.ki, self.kd = (np.asarray(x, dtype=np.float64) for x in (kp, ki, kd))
        self.vmax = np.asarray(max_velocity_rad_s, dtype=np.float64)
        self.integral = np.zeros(24)
        self.prev_error: np.ndarray | None = None

    def reset(self) -> None:
        self.integral[:] = 0.0
        self.prev_error = None

    def update(self, target_rad: np.ndarray, measured_rad: np.ndarray, dt_s: float) -> np.ndarray:
        """Velocity commands ``[24]`` rad/s, each within +-max_velocity."""
        e = np.asarray(target_rad) - np.asarray(measured_rad)
        d = np.zeros(24) if self.prev_error is None or dt_s <= 0 else (e - self.prev_error) / dt_s
        self.prev_error = e
        raw = self.kp * e + self.ki * self.integral + self.kd * d
        saturated = (np.abs(raw) >= self.vmax) & (np.sign(raw) == np.sign(e))
        self.integral = np.where(saturated, self.integral, self.integral + e * dt_s)
        limit = np.divide(self.vmax, self.ki, out=np.full(24, np.inf), where=self.ki > 0)
        self.integral = np.clip(self.integral, -limit, limit)
        out = self.kp * e + self.ki * self.integral + self.kd * d
        return np.clip(out, -self.vmax, self.vmax)
