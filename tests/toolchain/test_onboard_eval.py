"""The evaluation on onboard sensing (toolchain.onboard_eval, issue 17)."""

import numpy as np
import pytest

from onboard.bundle import load_bundle
from onboard.control import PolicyStep
from onboard.sensing import Fusion, SensorTable
from onboard.spool import SpoolParams
from toolchain.controllers import from_spec
from toolchain.evaluate import run_trial
from toolchain.onboard_eval import OnboardSensingController
from toolchain.pool import WorldSpec

BUNDLE = "models/gps-sync-flat-normal"


def _fused_on_the_ground():
    """A robot resting after reset: its readings through the service's fusion."""
    ep = WorldSpec().build()
    step = ep.reset(11)
    table, fusion = SensorTable(), Fusion(SpoolParams.nominal())
    for _ in range(5):
        table.encoder_rad[:] = step.sensors.encoder_rad
        table.accel[:] = step.sensors.accel_m_s2
        table.gyro[:] = step.sensors.gyro_rad_s
        fusion.track(table, 0.02)
    return fusion.fuse(table)


def test_the_commanded_direction_from_a_higher_layer_reaches_the_observation():
    bundle = load_bundle(BUNDLE)
    fused = _fused_on_the_ground()
    seen = {}
    for deg in (0.0, 90.0):
        ps = PolicyStep(bundle, 0.0, 1, (0.5, 1.5))
        res = ps.step(fused, heading_of=lambda face, d=deg: np.radians(d))
        assert res.fault is None and res.face is not None
        seen[deg] = (res.observation, res.remap.j, ps.tracker.goal_world())
    g0, g90 = seen[0.0][2], seen[90.0][2]
    assert abs(float(g0 @ g90)) < 1e-9, "90 degrees apart in the face's frame"
    assert not np.allclose(seen[0.0][0], seen[90.0][0])
    # without heading_of the configured heading is used: 90 degrees configured = 90 commanded
    ps = PolicyStep(bundle, np.radians(90.0), 1, (0.5, 1.5))
    assert np.allclose(ps.step(fused).observation, seen[90.0][0])


def test_a_trial_on_onboard_sensing_rolls_and_mostly_knows_its_face():
    """5 s of the shipped GPS bundle through the estimation path, and the same on the true state:
    both roll toward the waypoint; the debounced face is right on most ticks (the debouncer
    lags 0.3 s at each change). Measured when written (seed 4,000,000, 30 s): 16.8 cm/s on
    onboard sensing, 18.9 on the true state, the debounced face wrong on 73 of 298 ticks."""
    ep = WorldSpec().build()
    ctrl = OnboardSensingController(BUNDLE, ep.cfg.robot.rest_bounds_m)
    onboard = run_trial(ep, ctrl, 4_000_000, 8.0)
    truth = run_trial(ep, from_spec(("bundle", BUNDLE), 1.94), 4_000_000, 8.0)
    assert not onboard.diverged and onboard.duration_s == pytest.approx(8.0)
    assert onboard.forward_cm_s > 8.0, onboard.forward_cm_s
    assert truth.forward_cm_s > 8.0, truth.forward_cm_s
    assert ctrl.faces >= 70 and ctrl.wrong < 0.4 * ctrl.faces, (ctrl.faces, ctrl.wrong)
    # the two paths differ (the estimate is not the truth)
    assert onboard.track_xy != truth.track_xy


def test_onboard_sensing_needs_a_bundle(tmp_path, capsys):
    from toolchain.cli import main

    code = main(
        ["eval", "--quickstep", "results/quickstep/normal.json", "--onboard-sensing", "--trials", "1",
         "--seconds", "1", "--out", str(tmp_path / "x")]
    )  # fmt: skip
    assert code == 2
    assert "--onboard-sensing needs --bundle" in capsys.readouterr().err


def test_the_debounce_count_reaches_the_service_step_and_survives_reset():
    ctrl = OnboardSensingController(BUNDLE, (0.5, 1.5), debounce=1)
    assert ctrl.policy.debouncer.k == 1
    ctrl.reset()
    assert ctrl.policy.debouncer.k == 1
    assert OnboardSensingController(BUNDLE, (0.5, 1.5)).policy.debouncer.k == 3  # the service's
