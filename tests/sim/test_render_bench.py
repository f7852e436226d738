import numpy as np
import pytest

from sim.physics import terrain as T
from sim.physics.episode import Episode
from sim.physics.params import SimConfig
from sim.render import Recording, record, render


@pytest.mark.parametrize("kind", ["flat", "rough", "ascent"])
def test_render_writes_a_picture_of_each_terrain(tmp_path, kind):
    ep = Episode(SimConfig(), T.make(kind, seed=0))
    ep.reset(seed=0)
    rec = record(ep, lambda s: np.full(24, 0.55 * 1.94), seconds=0.4, every=2)
    rec = Recording(rec.frames, rec.waypoints, rec.events, rec.terrain, kind)
    out = render(rec, tmp_path / f"{kind}.png")
    assert out.stat().st_size > 10_000
    gif = render(rec, tmp_path / f"{kind}.gif")
    assert gif.read_bytes()[:3] == b"GIF"


def test_bench_prints_the_contract_line(capsys):
    from sim.bench import main

    assert main(["--steps", "20", "--no-parallel"]) == 0
    got = capsys.readouterr()
    last = got.out.strip().splitlines()[-1]
    assert last.startswith("sim: control_steps_per_s=") and "overhead_ratio=" in last
    assert got.err.startswith("sim.bench: Flat, 20 control steps")  # progress, not on stdout


def test_render_drives_a_bundle_as_the_toolchain_rolls_it_out(tmp_path, capsys):
    """``sim.render --bundle`` (issue 19): the rendered robot is driven by the bundle's policy
    through the toolchain's controller, step for step what an evaluation rollout does."""
    import argparse
    from pathlib import Path

    from sim.render import _driver, main
    from toolchain.controllers import BundlePolicy

    bundle = str(Path(__file__).resolve().parents[2] / "models" / "gps-sync-flat-normal")
    assert main(["--bundle", bundle, "--seconds", "1", "--out", str(tmp_path / "b.png")]) == 0
    assert (tmp_path / "b.png").stat().st_size > 10_000
    err = capsys.readouterr().err
    assert "sim.render: simulating: 1.0/1.0 s (100 %" in err, err  # (drawing: GIFs only)
    runs = []
    for how in ("render", "toolchain"):
        ep = Episode(SimConfig(), T.make("flat", seed=3))
        ep.reset(3)
        if how == "render":
            a = argparse.Namespace(bundle=bundle, policy=None, quickstep=None, seed=3)
            drive, name = _driver(a, ep)
            assert name == "gps-sync-flat-normal"
        else:
            ctrl = BundlePolicy(bundle).build(ep)
            ctrl.reset()

            def drive(step, ctrl=ctrl, ep=ep):
                return ctrl.decide(step, ep.goal_direction()).target_rest_m

        rec = record(ep, drive, seconds=1.0, every=5)
        runs.append(np.array([f.node_pos_m for f in rec.frames]))
    assert np.array_equal(runs[0], runs[1])
    assert np.linalg.norm(runs[0][-1].mean(axis=0) - runs[0][0].mean(axis=0)) > 0.01


def test_render_replays_an_evaluation_trial_on_its_terrain(tmp_path, monkeypatch):
    """The trial seed does not reseed the mesh (``--terrain-seed``, default 0 as in eval), and on
    ascent the rendered trial is the Ascent task's six uphill waypoints."""
    import sim.render as render_mod

    seen = []
    monkeypatch.setattr(render_mod, "render", lambda rec, out, **_: seen.append(rec) or out)
    args = ["--terrain", "ascent", "--slope", "20", "--seconds", "0.2", "--out", "x.gif"]
    assert render_mod.main([*args, "--seed", "1000003"]) == 0
    assert render_mod.main([*args, "--seed", "1000004", "--terrain-seed", "7"]) == 0
    want = T.make("ascent", 0, 20.0).heights_m
    assert np.array_equal(seen[0].terrain.heights_m, want)
    assert not np.array_equal(seen[1].terrain.heights_m, want)
    assert len(seen[0].waypoints) == 6 and np.all(np.diff(seen[0].waypoints[:, 0]) > 0)


def test_render_draws_the_rough_field_eval_was_asked_for(tmp_path, monkeypatch, capsys):
    """``--rough-slope`` and ``--rough-field`` build the ground as ``toolchain eval``'s do; they
    are refused off Rough, and a bad field is a one-line usage error."""
    import sim.render as render_mod

    seen = []
    monkeypatch.setattr(render_mod, "render", lambda rec, out, **_: seen.append(rec) or out)
    args = ["--terrain", "rough", "--seconds", "0.1", "--out", "x.gif"]
    assert render_mod.main([*args, "--rough-slope", "25", "--rough-field", "0.5,0.8,0"]) == 0
    want = T.make("rough", 0, rough_slope_deg=25.0, rough_field=(0.5, 0.8, 0.0)).heights_m
    assert np.array_equal(seen[0].terrain.heights_m, want)
    assert not np.array_equal(want, T.make("rough", 0, rough_slope_deg=25.0).heights_m)
    for bad, says in (
        (["--rough-field", "0.5,0.1,0"], "correlation length must be in"),
        (["--rough-field", "0.5,0.8"], "is not three numbers"),
    ):
        with pytest.raises(SystemExit) as exc:
            render_mod.main([*args, *bad])
        assert exc.value.code == 2 and says in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        render_mod.main(["--terrain", "flat", "--rough-slope", "25", "--out", "x.gif"])
    assert exc.value.code == 2 and "need --terrain rough" in capsys.readouterr().err


def test_a_recording_stops_when_every_waypoint_is_resolved():
    from sim.physics.waypoints import WaypointConfig

    ep = Episode(SimConfig(), T.make("ascent", seed=0))
    ep.waypoints = WaypointConfig(uphill_timeout_s=0.3)
    ep.reset(2, uphill=True)
    rec = record(ep, lambda _s: np.full(24, 0.56 * 1.94), seconds=30.0, every=5)
    assert ep.tracker.finished and len(rec.events) == 6
    assert rec.frames[-1].time_s < 3.0  # six 0.3 s timeouts, not 30 s


def test_render_runs_the_stall_kick_as_the_toolchain_does(tmp_path):
    """``sim.render --stall-kick``: the same kicks, step for step, as ``toolchain eval
    --stall-kick`` (a constant shape holds the robot still, so it kicks; the shape is not
    symmetric, so the turned direction picks other frames and moves the robot)."""
    import argparse
    import json

    from onboard.robot.stall import StallRule
    from sim.render import _driver
    from toolchain.controllers import QuickStepFile

    q = tmp_path / "still.json"
    q.write_text(json.dumps({"u_bar_b": np.linspace(0.4, 0.6, 24).tolist()}))  # asymmetric
    rule = StallRule(1.0, 0.5, 45.0)
    runs = []
    for how in ("render", "toolchain", "no kick"):
        ep = Episode(SimConfig(), T.make("flat", seed=3))
        ep.reset(3)
        if how != "toolchain":
            kick = rule if how == "render" else None
            a = argparse.Namespace(bundle=None, policy=None, quickstep=str(q), stall_kick=kick)
            drive, name = _driver(a, ep)
            assert name == ("still, stall kick" if kick else "still")
        else:
            ctrl = QuickStepFile(str(q)).build(ep)
            ctrl.set_stall(rule)
            ctrl.reset()

            def drive(step, ctrl=ctrl, ep=ep):
                return ctrl.decide(step, ep.goal_direction()).target_rest_m

        rec = record(ep, drive, seconds=4.0, every=5)
        runs.append(np.array([f.node_pos_m for f in rec.frames]))
    assert ctrl.kicks >= 2
    assert np.array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])  # the kicks moved the robot
