"""Issue 7: the onboard service with the wizard's file on the perturbed robot (HIL, two
processes) against the nominal file, and against the unperturbed robot."""

import pytest

from calibration.technician import perturbed_robot, run_wizard
from sim.hil import run_hil


@pytest.mark.slow
def test_wizard_file_tracks_better_and_rolls_like_the_unperturbed_robot(tmp_path):
    spools, tau = perturbed_robot(7)
    rc, _ = run_wizard(tmp_path / "wizard", spools, tau, repeats=4)
    assert rc == 0
    cal = str(tmp_path / "wizard" / "calibration.toml")
    wiz = run_hil(
        seconds=60, spools=spools, motor_tau_s=tau, calibration=cal, out_dir=tmp_path / "a"
    )
    nom = run_hil(seconds=60, spools=spools, motor_tau_s=tau, out_dir=tmp_path / "b")
    ref = run_hil(seconds=60, out_dir=tmp_path / "c")
    print(
        f"rest RMS wizard {wiz.rest_rms_error_m:.4f} nominal {nom.rest_rms_error_m:.4f} ref {ref.rest_rms_error_m:.4f}"
    )
    print(f"speed wizard {wiz.speed_cm_s:.1f} unperturbed {ref.speed_cm_s:.1f}")
    # measured 10.45 vs 32.4 mm (3.1x; docs/calibration.md)
    assert nom.rest_rms_error_m >= 3.0 * wiz.rest_rms_error_m
    assert abs(wiz.speed_cm_s - ref.speed_cm_s) <= 0.1 * ref.speed_cm_s
