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
