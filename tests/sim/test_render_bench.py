import numpy as np
import pytest

from sim import terrain as T
from sim.episode import Episode
from sim.params import SimConfig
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
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("sim: control_steps_per_s=") and "overhead_ratio=" in last


def test_render_drives_a_bundle_as_the_toolchain_rolls_it_out(tmp_path, capsys):
    """``sim.render --bundle`` (issue 19): the rendered robot is driven by the bundle's policy
    through the toolchain's controller, step for step what an evaluation rollout does."""
    import argparse
    from pathlib import Path

    from sim.render import _driver, main
    from toolchain.controllers import from_spec

    bundle = str(Path(__file__).resolve().parents[2] / "models" / "gps-sync-flat-normal")
    assert main(["--bundle", bundle, "--seconds", "1", "--out", str(tmp_path / "b.png")]) == 0
    assert (tmp_path / "b.png").stat().st_size > 10_000
    runs = []
    for how in ("render", "toolchain"):
        ep = Episode(SimConfig(), T.make("flat", seed=3))
        ep.reset(3)
        if how == "render":
            a = argparse.Namespace(bundle=bundle, policy=None, quickstep=None, seed=3)
            drive, name = _driver(a, ep)
            assert name == "gps-sync-flat-normal"
        else:
            ctrl = from_spec(("bundle", bundle), ep.cfg.robot.b)
            ctrl.reset()

            def drive(step, ctrl=ctrl, ep=ep):
                return ctrl.decide(step, ep.goal_direction()).target_rest_m

        rec = record(ep, drive, seconds=1.0, every=5)
        runs.append(np.array([f.node_pos_m for f in rec.frames]))
    assert np.array_equal(runs[0], runs[1])
    assert np.linalg.norm(runs[0][-1].mean(axis=0) - runs[0][0].mean(axis=0)) > 0.01
