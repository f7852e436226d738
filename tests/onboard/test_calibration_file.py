"""The calibration file: round trip, the optional IMU mountings, refusals."""

import numpy as np
import pytest

from onboard.calibration_file import (
    load_calibration,
    nominal_text,
    parse_calibration,
    with_imu_rotation,
)
from onboard.errors import CalibrationFileError
from onboard.robot.orientation import matrix_to_rotvec, rotvecs_to_matrices


def _rotations(seed=0):
    rv = np.random.default_rng(seed).normal(size=(24, 3))
    rv *= (np.random.default_rng(seed + 1).uniform(0, 3.1, 24) / np.linalg.norm(rv, axis=1))[
        :, None
    ]
    return rotvecs_to_matrices(rv)


def test_nominal_file_has_no_imu_mountings():
    assert load_calibration().imu_rotation is None


def test_imu_mountings_round_trip_and_the_rest_of_the_file_is_kept():
    rot = _rotations()
    text = with_imu_rotation(nominal_text(), rot)
    assert text.count("imu_rotvec_rad") == 24
    assert text.startswith("# Nominal calibration")  # comments kept
    cal = parse_calibration(text)
    assert np.allclose(cal.imu_rotation, rot, atol=1e-5)
    assert np.allclose(cal.spools.radius_m, load_calibration().spools.radius_m)
    # setting them again replaces, not duplicates
    again = with_imu_rotation(text, rot[::-1].copy())
    assert again.count("imu_rotvec_rad") == 24
    assert np.allclose(parse_calibration(again).imu_rotation, rot[::-1], atol=1e-5)
    for r in rot:  # the log map inverts the exponential up to pi
        assert np.allclose(rotvecs_to_matrices(matrix_to_rotvec(r)[None])[0], r, atol=1e-9)


@pytest.mark.parametrize(
    "line, reason",
    [
        ("imu_rotvec_rad = [0.1, 0.2]", "three finite numbers"),
        ('imu_rotvec_rad = [0.1, "x", 0.2]', "three finite numbers"),
        ("imu_rotvec_rad = [nan, 0.0, 0.0]", "three finite numbers"),
        ("imu_rotvec_rad = [4.0, 0.0, 0.0]", "at most pi"),
    ],
)
def test_bad_imu_mountings_are_refused(line, reason):
    text = with_imu_rotation(nominal_text(), _rotations())
    lines = text.splitlines()
    i = next(k for k, s in enumerate(lines) if s.startswith("imu_rotvec_rad"))
    lines[i] = line
    with pytest.raises(CalibrationFileError, match=reason):
        parse_calibration("\n".join(lines))


def test_imu_mountings_on_some_modules_only_are_refused():
    text = with_imu_rotation(nominal_text(), _rotations())
    lines = text.splitlines()
    i = next(k for k, s in enumerate(lines) if s.startswith("imu_rotvec_rad"))
    del lines[i]
    with pytest.raises(CalibrationFileError, match="23 of 24 modules"):
        parse_calibration("\n".join(lines))
