"""The classifier's gravity filter (onboard.features.GravityFilter, features version 2)."""

import numpy as np
import pytest

from onboard.features import GravityFilter, classifier_features, filtered_features
from onboard.robot.orientation import rotvecs_to_matrices


def _angle_deg(a, b):
    cos = np.einsum("ij,ij->i", a, b) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_at_rest_the_features_are_the_accelerometer_directions():
    rng = np.random.default_rng(0)
    accel = rng.normal(size=(24, 3)) * 9.81
    f = GravityFilter()
    for _ in range(5):
        f.update(accel, np.zeros((24, 3)), 0.02)
    np.testing.assert_allclose(f.features, classifier_features(accel), atol=1e-6)


def test_a_turning_module_is_tracked_through_the_gyro_not_its_own_acceleration():
    """Modules turning at 2 rad/s about random axes with 6 m/s^2 of their own acceleration for a
    second: the filter stays on gravity, the raw accelerometer does not."""
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(24, 3))
    w = 2.0 * axes / np.linalg.norm(axes, axis=1, keepdims=True)  # body-frame rate, rad/s
    up = np.array([0.0, 0.0, 9.81])
    dt, f = 0.02, GravityFilter()
    rot = np.repeat(np.eye(3)[None], 24, axis=0)  # body -> world
    worst_filter, worst_raw = 0.0, 0.0
    for k in range(50):
        g_body = np.einsum("mji,j->mi", rot, up)  # specific force of gravity, body frame
        push = rng.normal(size=(24, 3)) * 6.0 if k > 10 else np.zeros((24, 3))
        f.update(g_body + push, w, dt)
        if k > 10:
            worst_filter = max(worst_filter, _angle_deg(f.g, g_body).max())
            worst_raw = max(worst_raw, _angle_deg(g_body + push, g_body).max())
        rot = rot @ rotvecs_to_matrices(w * dt)
    assert worst_filter < 3.0, worst_filter
    assert worst_raw > 30.0


def test_a_dead_accelerometer_gives_zeros_and_restarts_from_its_reading():
    accel = np.tile([0.0, 0.0, 9.81], (24, 1))
    f = GravityFilter()
    f.update(accel, np.zeros((24, 3)), 0.02)
    dead = accel.copy()
    dead[4] = 0.0
    f.update(dead, np.zeros((24, 3)), 0.02)
    assert not f.features.reshape(24, 3)[4].any()
    turned = accel.copy()
    turned[4] = [9.81, 0.0, 0.0]
    f.update(turned, np.zeros((24, 3)), 0.02)
    np.testing.assert_allclose(f.features.reshape(24, 3)[4], [1.0, 0.0, 0.0], atol=1e-6)
    f.reset()
    assert not f.features.any()


def test_the_training_helper_is_the_same_filter():
    rng = np.random.default_rng(2)
    acc, gyr = rng.normal(size=(20, 24, 3)) + [0, 0, 9.81], rng.normal(size=(20, 24, 3))
    f = GravityFilter()
    seq = np.array([f.update(a, w, 0.02).ravel() for a, w in zip(acc, gyr, strict=True)])
    np.testing.assert_allclose(filtered_features(acc, gyr, 0.02), seq.astype(np.float32))
    with pytest.raises(ValueError):
        GravityFilter(0.0)
