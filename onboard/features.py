"""Classifier input: what the bottom-triangle kNN sees (paper Sec. 8.1), shared by training and
the robot.

Features, version 1: the 24 modules' accelerometer vectors, each scaled to unit length (the
direction of the specific force, i.e. of "up" when the robot is at rest), in module frames,
module-major: ``[72]`` float32. Unit length makes the classifier independent of the gravity
magnitude and of accelerometer scale errors. A module reading exactly zero (dead sensor) gives
zeros.
"""

from __future__ import annotations

import numpy as np

FEATURES_VERSION = 1
N_FEATURES = 72


def classifier_features(accel_m_s2: np.ndarray) -> np.ndarray:
    """``[..., 24, 3]`` accelerometer readings -> ``[..., 72]`` float32 features."""
    a = np.asarray(accel_m_s2, dtype=np.float64)
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    unit = np.divide(a, n, out=np.zeros_like(a), where=n > 1e-9)
    return unit.reshape(*a.shape[:-2], N_FEATURES).astype(np.float32)
