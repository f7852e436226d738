import numpy as np
import pytest

from onboard.robot import select
from onboard.robot.remap import reduce_cables
from sim.physics.worldspec import WorldSpec
from tests import shipped
from toolchain.controllers import BundlePolicy, OnnxPolicy, QuickStepShape, quickstep
from toolchain.evaluate import run_trial, summarise
from toolchain.pool import run_parallel

B = 1.94


def _trial(ep, u, seed, seconds):
    return run_trial(ep, quickstep(u, B), seed, seconds)


def test_quickstep_applies_the_constant_reduced_shape_through_the_remap():
    ep = WorldSpec().build()
    step = ep.reset(3)
    u = np.linspace(0.3, 0.7, 24)
    g = np.array([0.0, 1.0])
    d = quickstep(u, B).decide(step, g)
    h = select(step.truth.node_pos_m, g)
    assert d.remap.j == h.j
    assert np.allclose(reduce_cables(d.target_rest_m, h) / B, u)
    with pytest.raises(ValueError):
        quickstep(np.zeros(3), B)


def test_trial_metrics_and_summary():
    ep = WorldSpec().build()
    r = run_trial(ep, quickstep(np.full(24, 0.56), B), seed=1, duration_s=3.0)
    assert r.duration_s == pytest.approx(3.0)
    assert not r.diverged and r.hits >= 0 and r.misses == 0  # no 10 s timeout within 3 s
    assert abs(r.forward_cm_s) < 20, "a neutral constant shape should not roll fast"
    s = summarise([r, r])
    assert s["hits"]["std"] == 0.0 and s["forward_cm_s"]["mean"] == pytest.approx(r.forward_cm_s)


def test_parallel_rollouts_reproduce_serial_ones():
    args = [(np.full(24, 0.5), s, 1.0) for s in (5, 6)]
    serial = list(run_parallel(WorldSpec(), _trial, args, workers=1))
    parallel = list(run_parallel(WorldSpec(), _trial, args, workers=2))
    assert [r.track_xy for r in serial] == [r.track_xy for r in parallel]


def _spec_trial(ep, spec, seed, seconds):
    return run_trial(ep, spec.build(ep), seed, seconds)


def test_the_shipped_steering_rule_beats_eq10_on_the_shipped_shape():
    # validation seeds (toolchain.steer), not the evaluation's; 8 x 40 s. Measured when written:
    # steered 11.8 cm/s toward the waypoint and 4.75 hits per trial, Eq. 10 7.9 cm/s and 2.4

    bundle = "models/quickstep-flat-normal"
    shape = shipped.quickstep_shape()
    steered_spec, eq10_spec = BundlePolicy(bundle), QuickStepShape(shape)
    seeds = [4_000_000 + i for i in range(8)]
    args = [(spec, s, 40.0) for spec in (steered_spec, eq10_spec) for s in seeds]
    res = list(run_parallel(WorldSpec(), _spec_trial, args))
    steered, eq10 = summarise(res[:8]), summarise(res[8:])
    fwd_s, fwd_e = steered["forward_cm_s"]["mean"], eq10["forward_cm_s"]["mean"]
    assert fwd_s > fwd_e + 1.5, (fwd_s, fwd_e)
    assert steered["hits"]["mean"] > eq10["hits"]["mean"], (steered["hits"], eq10["hits"])


def test_the_trained_normal_policy_beats_the_steered_quickstep():
    """Issue 16's regression test: the committed GPS-SyNC Flat/Normal policy
    (the ``gps-sync-flat-normal`` bundle's, run gps-flat-normal-p2; 23.7 hits in 64 x 100 s) against the
    shipped, steered QuickStep (10.7), on validation seeds, 6 x 40 s each. Measured when written
    (2026-12-15): 8.67 hits, 0.0 misses against QuickStep's 5.0 hits, 1.17 misses; the floors
    (1.5x QuickStep's hits, at least 7) fail for a policy no better than the shipped one."""
    policy = shipped.policy().read_bytes()
    seeds = [4_000_000 + i for i in range(6)]
    specs = (OnnxPolicy(policy), BundlePolicy("models/quickstep-flat-normal"))
    args = [(spec, s, 40.0) for spec in specs for s in seeds]
    res = list(run_parallel(WorldSpec(), _spec_trial, args))
    gps, qs = summarise(res[:6]), summarise(res[6:])
    h_gps, h_qs = gps["hits"]["mean"], qs["hits"]["mean"]
    assert h_gps >= 1.5 * h_qs and h_gps >= 7.0, (h_gps, h_qs)
    assert gps["misses"]["mean"] <= qs["misses"]["mean"], (gps["misses"], qs["misses"])


def test_lambda_lambda_visits_tell_a_flicker_from_a_traverse():
    from onboard.robot.topology import topology
    from toolchain.evaluate import lambda_lambda_visits

    ft = topology().face_type  # faces 0, 1, 4 are Lambda; 2, 3 Delta
    # 0 -(LL)-> 1 for 2 steps -(LL)-> back to 0: a flicker; 0 -> 2 (Delta) -> 4 -(LL)-> 1 to the end
    faces, entered = [0, 1, 0, 2, 4, 1], [0, 10, 12, 30, 40, 55]
    ll, dwell, flicker = lambda_lambda_visits(faces, entered, 70, ft)
    assert ll == 3 and dwell == [2, 18, 15] and flicker == 1
    # the same sequence with a long stay on face 1: a traverse that happened to come back
    ll, dwell, flicker = lambda_lambda_visits([0, 1, 0], [0, 10, 20], 30, ft)
    assert ll == 2 and dwell == [10, 10] and flicker == 0


def test_the_steered_quickstep_lambda_lambda_transitions_are_traverses_not_flicker():
    """Issue 16: the paper's QuickStep has no Lambda->Lambda transitions by construction; ours has
    6 % (the decision log). Measured when written (4 validation trials x 40 s): 2 of 56
    transitions were Lambda->Lambda, entering a Lambda face for 16 and 22 control steps; none a
    flicker (the 64-trial numbers are in the ablation log)."""
    args = [(BundlePolicy("models/quickstep-flat-normal"), 4_000_000 + i, 40.0) for i in range(4)]
    res = list(run_parallel(WorldSpec(), _spec_trial, args))
    s = summarise(res)
    assert sum(r.lambda_lambda for r in res) > 0, "the shape no longer crosses Lambda edges"
    assert s["lambda_lambda_flicker_share"]["mean"] == 0.0, s["lambda_lambda_flicker_share"]
    assert s["lambda_lambda_dwell_min_steps"]["mean"] >= 5, s["lambda_lambda_dwell_min_steps"]


def test_an_ascent_trial_ends_when_every_waypoint_is_resolved_and_is_scored_both_ways():
    from sim.physics.waypoints import WaypointConfig
    from toolchain import ascent

    ep = WorldSpec(terrain="ascent").build()
    ep.waypoints = WaypointConfig(uphill_timeout_s=1.0)
    r = run_trial(ep, quickstep(np.full(24, 0.56), B), seed=1, duration_s=30.0, uphill=True)
    assert r.misses + r.hits == 6 and 5.5 < r.duration_s < 7.0  # six 1 s timeouts, then stop
    hit = [[], [0, 1, 2, 3, 4, 5], [0, 1, 2, 4, 5], [0, 1, 3], [0, 1], [0, 1, 2, 3, 4, 5]]
    s = ascent.summary(hit, 6)
    assert s["counts"] == [1, 0, 1, 1, 0, 1, 2] and s["top_share"] == 2 / 6  # all six hit
    assert s["halfway_share"] == 4 / 6  # 3 or more of 6 hit
    # the top waypoint hit: the trial that missed waypoint 4 (index 3) on the way reached the
    # top, and the one that hit 1, 2 and 4 reached past halfway
    assert s["highest_counts"] == [1, 0, 1, 0, 1, 0, 3] and s["top_reached_share"] == 3 / 6
    assert s["halfway_reached_share"] == 4 / 6
    doc = {"per_trial": [{"waypoints_hit": h} for h in hit], "ascent": {"waypoints": 6}}
    assert ascent.summary_of(doc) == s
    assert "top 33 %" in ascent.line(s) and "top 50 %" in ascent.line(s)


def test_fig22_is_drawn_from_several_ascent_evaluations(tmp_path, capsys, monkeypatch):
    import json

    from toolchain import ascent

    dirs = []
    six, gap = [0, 1, 2, 3, 4, 5], [0, 1, 2, 4, 5]
    for slope, hits in ((20.0, [six, six, [0, 1, 2]]), (25.0, [[0], gap, six])):
        d = tmp_path / f"a{slope:g}"
        d.mkdir()
        doc = {"controller": "p", "system": "fast", "trials": 3, "slope_deg": slope}
        doc["per_trial"] = [{"waypoints_hit": h} for h in hits]
        doc["ascent"] = ascent.summary(hits, 6)
        (d / "results.json").write_text(json.dumps(doc))
        dirs.append(str(d))
    out = tmp_path / "fig22.png"
    assert ascent.main(dirs) == 0 and not out.exists()  # without --out: both readings printed
    said = capsys.readouterr().out
    assert "3 trials at 25 deg; all hit: [0, 1, 0, 0, 0, 1, 1] (0..6), top 33 %" in said
    assert "top waypoint hit: highest [0, 1, 0, 0, 0, 0, 2], top 67 %" in said
    assert ascent.main([*dirs, "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    (tmp_path / "flat").mkdir()
    (tmp_path / "flat" / "results.json").write_text(json.dumps({"controller": "p"}))
    with pytest.raises(SystemExit) as exc:
        ascent.main([str(tmp_path / "flat"), "--out", str(out)])
    assert exc.value.code == 2 and "no Ascent evaluation" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # --name, when given, names every directory
        ascent.main([*dirs, "--out", str(out), "--name", "only-one"])
    assert exc.value.code == 2 and "--name given 1 times for 2" in capsys.readouterr().err
    drawn: list = []
    monkeypatch.setattr(ascent, "plot_histograms", lambda docs, _out: drawn.extend(docs))
    assert ascent.main([*dirs, "--out", str(out), "--name", "A", "--name", "B"]) == 0
    assert [d["controller"] for d in drawn] == ["A", "B"]
