"""Issue 7: the onboard service with the wizard's file on the perturbed robot (HIL, two
processes) against the nominal file, and against the unperturbed robot."""

import pytest

from sim.hil import run_hil
from sim.technician import perturbed_robot, run_wizard
from tests import shipped as fixtures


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


@pytest.mark.slow
def test_wizard_bundle_classifies_and_rolls_a_robot_with_turned_imus(tmp_path):
    """Step 6 on a robot whose 24 IMUs are clocked about their bars by any angle: the shipped
    classifier fails on it, the wizard's retrained one does not (held-out rollouts of the
    QuickStep controller, the knn CLI's held-out seeds); with spools and motors perturbed too,
    the unchanged service with the wizard's file and bundle rolls like the unperturbed robot."""

    import numpy as np

    from onboard.bundle import load_bundle
    from sim.physics.worldspec import WorldSpec
    from sim.technician import perturbed_imus
    from toolchain import knn

    spools, tau = perturbed_robot(7)
    mounts = perturbed_imus(7)
    rc, tech = run_wizard(tmp_path / "w", spools, tau, repeats=4, faces=20, mount_error=mounts)
    assert rc == 0, "\n".join(tech.transcript)[-2000:]
    u = fixtures.quickstep_shape()
    spec = WorldSpec(imu_mount_seed=7, imu_clocking_deg=180.0, imu_tilt_deg=3.0)
    x, y = knn.collect_samples(spec, u, list(range(3_000_000, 3_000_016)), 600)
    shipped = float(np.mean(load_bundle("models/quickstep-flat-normal").classify(x) == y))
    wizard = float(np.mean(load_bundle(tmp_path / "w" / "bundle").classify(x) == y))
    # the whole robot differs from the design (spools, motors, IMUs): shipped files vs the wizard's
    robot = {"spools": spools, "motor_tau_s": tau, "mount_error": mounts}
    a = run_hil(seconds=60, out_dir=tmp_path / "a", **robot)
    b = run_hil(
        seconds=60,
        calibration=str(tmp_path / "w" / "calibration.toml"),
        bundle=str(tmp_path / "w" / "bundle"),
        out_dir=tmp_path / "b",
        **robot,
    )
    print(
        f"accuracy shipped {shipped:.3f} wizard {wizard:.3f}; speed {a.speed_cm_s:.1f} {b.speed_cm_s:.1f}"
    )
    # measured with features v2 (the gravity filter): 64.2 % -> 94.9 % (robot as designed,
    # shipped: 95.2 %); 5.5 -> 16.6 cm/s (unperturbed robot, shipped files: 16.6 cm/s); with
    # v1 it was 42.9 % -> 93.3 %, -0.4 -> 16.5 cm/s
    assert shipped < 0.75 and wizard > 0.9 and wizard - shipped > 0.2
    assert b.speed_cm_s >= 15.1 and a.speed_cm_s < 10.0
