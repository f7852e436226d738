"""Classifier input: what the bottom-triangle kNN sees (paper Sec. 8.1), shared by training and
the robot (``docs/bundle.md``, ``features_version``).

Features, version 2: the 24 modules' estimated gravity ("up") directions, unit vectors in module
frames, module-major: ``[72]`` float32. Each module runs a complementary filter
(``GravityFilter``) at the PID rate: the previous direction turned by the module's gyro over the
period, nudged toward the accelerometer's direction by ``FILTER_GAIN``. The paper's classifier
reads the 72 accelerometer values directly (version 1, ``classifier_features``); while the robot
tips over an edge those carry the bars' own accelerations, and the gyro-propagated direction
does not (held-out accuracy 93.5 % -> 95.2 % on the same rollouts, ``results/README.md``). At
rest the filter settles on the accelerometer's direction, so a static recording is
``classifier_features`` of its accelerometer readings. A module reading exactly zero (dead
sensor) gives zeros and starts again from its accelerometer when it reads again.
"""

from __future__ import annotations

import numpy as np

FEATURES_VERSION = 2
N_FEATURES = 72
N_MODULES = 24
# per update at FILTER_RATE_HZ (time constant 4 s); chosen on validation rollouts (results/README.md)
FILTER_GAIN = 0.005
FILTER_RATE_HZ = 50.0  # the PID rate: training rollouts sense every 20 ms too


# k x g = (k g^T).ravel() @ _CROSS (Levi-Civita; np.cross costs 4x as much for 24 rows)
_CROSS = np.zeros((9, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _CROSS[3 * _j + _k, _i], _CROSS[3 * _k + _j, _i] = 1.0, -1.0


def classifier_features(accel_m_s2: np.ndarray) -> np.ndarray:
    """``[..., 24, 3]`` accelerometer readings -> ``[..., 72]`` float32 unit directions (the
    features of a robot at rest; version 1's features)."""
    a = np.asarray(accel_m_s2, dtype=np.float64)
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    unit = np.divide(a, n, out=np.zeros_like(a), where=n > 1e-9)
    return unit.reshape(*a.shape[:-2], N_FEATURES).astype(np.float32)


class GravityFilter:
    """Per-module gravity direction from accelerometer and gyro (complementary filter).

    ``update(accel, gyro, dt)`` every sensor period; ``features`` is the ``[72]`` classifier
    input. The gyro over the period is the mean of this reading and the last (trapezoid); the
    direction seen by a module turning at w turns by -w dt (Rodrigues).
    """

    def __init__(self, gain: float = FILTER_GAIN) -> None:
        if not 0.0 < gain <= 1.0:
            raise ValueError("filter gain must be in (0, 1]")
        self.gain = gain
        self.g = np.zeros((N_MODULES, 3))  # zero rows: no estimate yet
        self._gyro = np.zeros((N_MODULES, 3))

    def reset(self) -> None:
        self.g[:] = 0.0
        self._gyro[:] = 0.0

    @property
    def features(self) -> np.ndarray:
        return self.g.reshape(N_FEATURES).astype(np.float32)

    def update(self, accel_m_s2: np.ndarray, gyro_rad_s: np.ndarray, dt_s: float) -> np.ndarray:
        a = np.asarray(accel_m_s2, dtype=np.float64)
        w = np.asarray(gyro_rad_s, dtype=np.float64)
        na = np.sqrt(np.einsum("ij,ij->i", a, a))[:, None]
        ok = na > 1e-9
        a_unit = np.divide(a, na, out=np.zeros_like(a), where=ok)
        th = -0.5 * (w + self._gyro) * dt_s  # rotation vector over the period
        self._gyro = w
        ang = np.sqrt(np.einsum("ij,ij->i", th, th))[:, None]
        k = np.divide(th, ang, out=np.zeros_like(th), where=ang > 1e-12)
        c, s = np.cos(ang), np.sin(ang)
        g = self.g
        cross = (k[:, :, None] * g[:, None, :]).reshape(N_MODULES, 9) @ _CROSS  # k x g
        pred = g * c + cross * s + k * np.einsum("ij,ij->i", k, g)[:, None] * (1.0 - c)
        fresh = np.einsum("ij,ij->i", g, g)[:, None] < 0.25  # no estimate yet: start from accel
        mix = np.where(fresh, a_unit, (1.0 - self.gain) * pred + self.gain * a_unit)
        n = np.sqrt(np.einsum("ij,ij->i", mix, mix))[:, None]
        self.g = np.where(ok, np.divide(mix, n, out=np.zeros_like(mix), where=n > 1e-9), 0.0)
        return self.g


def filtered_features(
    accel_m_s2: np.ndarray, gyro_rad_s: np.ndarray, dt_s: float, gain: float = FILTER_GAIN
) -> np.ndarray:
    """``[T, 24, 3]`` readings every ``dt_s`` -> ``[T, 72]`` features through one
    ``GravityFilter`` (what the service computes, for training data)."""
    f = GravityFilter(gain)
    return np.array(
        [
            f.update(a, w, dt_s).reshape(N_FEATURES)
            for a, w in zip(accel_m_s2, gyro_rad_s, strict=True)
        ],
        dtype=np.float32,
    )
