"""The evaluation on onboard sensing (toolchain.onboard_eval, issue 17)."""

import json

import numpy as np
import pytest

from onboard.bundle import load_bundle
from onboard.control import PolicyStep
from onboard.sensing import Fusion, SensorTable
from onboard.spool import SpoolParams
from sim.physics.worldspec import WorldSpec
from tests import shipped
from toolchain.controllers import BundlePolicy
from toolchain.evaluate import run_trial
from toolchain.onboard_eval import OnboardSensing, OnboardSensingController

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
    truth = run_trial(ep, BundlePolicy(BUNDLE).reduced(1.94), 4_000_000, 8.0)
    assert not onboard.diverged and onboard.duration_s == pytest.approx(8.0)
    assert onboard.forward_cm_s > 8.0, onboard.forward_cm_s
    assert truth.forward_cm_s > 8.0, truth.forward_cm_s
    assert ctrl.faces >= 70 and ctrl.wrong < 0.4 * ctrl.faces, (ctrl.faces, ctrl.wrong)
    # the two paths differ (the estimate is not the truth)
    assert onboard.track_xy != truth.track_xy


def test_onboard_sensing_needs_a_bundle(tmp_path, capsys):
    from toolchain.cli import main

    code = main(
        ["eval", "--quickstep", shipped.quickstep_json(), "--onboard-sensing", "--trials", "1",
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


def _policy_bytes() -> bytes:
    return (load_bundle(BUNDLE).path / "policy.onnx").read_bytes()


def test_a_training_rollout_on_onboard_sensing_records_the_service_frames():
    """Training on onboard sensing (issue 17): the rollout's observations and actions are in the
    frames the service chose; the reduction writes the applied action in the true frame (the
    same physical cables) and gives the permutation back into the service's frame."""
    from onboard.robot.remap import restore_cables
    from toolchain.controllers import frame
    from toolchain.gps.pairs import to_observed_frames
    from toolchain.gps.reduce import reduce_rollouts
    from toolchain.onboard_eval import OnboardPolicy
    from toolchain.rollout import collect

    ep = WorldSpec().build()
    ctrl = OnboardPolicy(BUNDLE, _policy_bytes()).build(ep)
    r = collect(ep, ctrl, 4_000_003, 40)
    assert r.policy_frames is not None and len(r.policy_frames) == r.steps == 40
    assert r.observed is not None and not r.observed[0] and r.observed[5:].all()  # debounce 3
    s = reduce_rollouts([r])
    assert s.obs_perm is not None and s.obs_perm.shape == (40, 24)
    for t in range(r.steps):
        h = frame(r.node_pos[t], r.goal[t])
        was = r.policy_frames[t]
        assert np.allclose(restore_cables(s.u[t], h), restore_cables(r.action[t], was))
        assert np.array_equal(s.obs[t], r.obs[t])
    # the S-step's target, in the service's frame, is the same physical action
    prec = np.broadcast_to(np.diag(np.arange(1.0, 25.0)), (40, 24, 24)).copy()
    y, u, lam, _ = to_observed_frames(s.obs, s.u, prec, s.obs_perm, s.observed)
    kept = np.flatnonzero(s.observed)
    assert len(y) == len(kept)
    for i, t in enumerate(kept):
        h = frame(r.node_pos[t], r.goal[t])
        was = r.policy_frames[t]
        assert np.allclose(restore_cables(u[i], was), restore_cables(s.u[t], h))
        # the precision follows its cable: the weight of a physical cable is unchanged
        w_obs = restore_cables(np.diag(lam[i]), was)
        w_true = restore_cables(np.diag(prec[t]), h)
        assert np.allclose(w_obs, w_true)


def test_a_tiny_gps_iteration_trains_on_onboard_sensing():
    from toolchain.gps.config import GpsConfig
    from toolchain.gps.cstep import CStepConfig
    from toolchain.gps.train import iteration

    cfg = GpsConfig(
        rollouts=3, steps=40, epochs=2, rollout_sensing="onboard", onboard_bundle=BUNDLE,
        cstep=CStepConfig(t_sub=5, components=2, min_class_points=30),
    )  # fmt: skip
    net, _ = iteration(WorldSpec(), None, 0, cfg, workers=1)  # QuickStep's first rollouts
    net, m = iteration(WorldSpec(), net, 1, cfg, workers=1)
    assert m["pairs"] > 50 and np.isfinite(m["s_step_loss"])
    assert 0 <= m["pairs_reframed"] <= m["pairs"]


def test_the_face_oracle_removes_the_classifier_errors():
    """``--oracle face``: the debounced face is wrong only while the debouncer lags a change."""
    ep = WorldSpec().build()
    est = OnboardSensingController(BUNDLE, ep.cfg.robot.rest_bounds_m)
    run_trial(ep, est, 4_000_000, 8.0)
    true = OnboardSensingController(BUNDLE, ep.cfg.robot.rest_bounds_m, oracle=("face",))
    run_trial(ep, true, 4_000_000, 8.0)
    assert true.wrong < est.wrong, (true.wrong, est.wrong)
    with pytest.raises(ValueError, match="unknown oracle"):
        OnboardSensingController(BUNDLE, (0.5, 1.5), oracle=("gyro",))


def test_the_shipped_bundle_on_onboard_sensing_beats_quickstep_with_its_own_classifier(tmp_path):
    """Issue 17's regression test, on validation seeds, 4 x 40 s each through the service's
    estimation path: the shipped GPS bundle (the P2 policy and a kNN trained on its own rollouts)
    against the same policy with QuickStep's classifier and against the QuickStep bundle.
    Measured when written (2026-12-15): the debounced face wrong on 15.2 % of the ticks against
    19.5 % with QuickStep's classifier; 17.1 cm/s forward against QuickStep's 10.5 (64 x 100 s
    standard seeds: 21.4 against 19.1 hits). The floors fail for a classifier no better than
    QuickStep's on this policy, or a bundle that does not out-roll QuickStep."""
    from toolchain.cli import main
    from toolchain.eval_job import trial as _eval_trial
    from toolchain.pool import run_parallel

    old = tmp_path / "p2-quickstep-knn"
    argv = ["bundle", "--policy", str(shipped.policy()), "--classifier"]
    assert main([*argv, "models/quickstep-flat-normal/classifier.onnx", "--out", str(old)]) == 0
    seeds = [4_000_000 + i for i in range(4)]
    bundles = (BUNDLE, str(old), "models/quickstep-flat-normal")
    specs = [OnboardSensing(b, 3) for b in bundles]
    args = [(spec, s, 40.0, False, 0.0) for spec in specs for s in seeds]
    res = [r for r, _ in run_parallel(WorldSpec(), _eval_trial, args)]
    ship, p2_qs_knn, qs = res[:4], res[4:8], res[8:]

    def wrong(rs):
        return sum(r.face_wrong for r in rs) / sum(r.face_ticks for r in rs)

    fwd = [float(np.mean([r.forward_cm_s for r in rs])) for rs in (ship, qs)]
    print("face wrong", wrong(ship), wrong(p2_qs_knn), "forward", fwd)
    assert wrong(ship) < 0.85 * wrong(p2_qs_knn), (wrong(ship), wrong(p2_qs_knn))
    assert fwd[0] > 1.2 * fwd[1], fwd


def test_a_bundle_stall_rule_runs_in_the_service_step(tmp_path):
    """``toolchain bundle --stall-kick`` writes the rule; the service's policy step (here behind
    onboard sensing) runs it: a constant neutral shape holds the robot, so it must kick."""
    from toolchain.cli import main

    q = tmp_path / "still.json"
    q.write_text(json.dumps({"u_bar_b": [0.5] * 24, "system": "normal", "terrain": "flat"}))
    b = tmp_path / "b"
    assert main(["bundle", "--quickstep", str(q), "--classifier",
                 "models/quickstep-flat-normal/classifier.onnx", "--stall-kick", "1,0.5,45",
                 "--out", str(b)]) == 0  # fmt: skip
    assert load_bundle(b).stall is not None
    ctrl = OnboardSensingController(str(b), (0.5, 1.5))
    assert ctrl.policy.stall is not None and ctrl.kicks == 0
    out = tmp_path / "eval"
    assert main(["eval", "--bundle", str(b), "--onboard-sensing", "--trials", "1", "--seconds",
                 "5", "--workers", "1", "--no-progress", "--out", str(out)]) == 0  # fmt: skip
    res = json.loads((out / "results.json").read_text())
    assert res["per_trial"][0]["kicks"] >= 2
