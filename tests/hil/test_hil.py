"""Hardware-in-the-loop (issue 5): the unchanged onboard service drives the simulated robot over a
simulated bus, Flat/Normal, shipped QuickStep bundle, constant heading."""

import json
from pathlib import Path

import pytest

from onboard.telemetry import latest_run
from sim.hil import run_hil

BUNDLE = str(Path(__file__).resolve().parents[2] / "models" / "quickstep-flat-normal")


def _ticks(out: Path) -> list[dict]:
    return [
        json.loads(line)
        for line in (latest_run(out / "telemetry") / "ticks.jsonl").read_text().splitlines()
    ]


@pytest.mark.parametrize("transport", ["tcp", "virtual"])
def test_hil_60s_constant_heading(tmp_path, transport):
    res = run_hil(seconds=60.0, bundle=BUNDLE, transport=transport, out_dir=tmp_path)
    print(f"HIL {transport}: {res.line()}")
    assert res.speed_cm_s >= 10.0, res.line()
    assert res.ticks >= 599
    ticks = _ticks(tmp_path)
    assert [t["tick"] for t in ticks] == list(range(len(ticks))), "no telemetry line lost"
    running = [t for t in ticks if t["obs"] is not None]
    assert len(running) > 500
    obs = running[-1]["obs"]  # the writer thread's summary of the observation
    assert 0.25 <= obs["rest_b"][0] <= obs["rest_b"][1] <= 0.75 and obs["omega_max"] >= 0
    assert len(running[-1]["setpoint_m"]) == 24 and len(running[-1]["measured_m"]) == 24
    assert (tmp_path / "ground_track.png").stat().st_size > 5000
    import can

    frames = list(can.LogReader(str(latest_run(tmp_path / "telemetry") / "bus.log")))
    assert len(frames) > 100_000, "the raw bus log replays with python-can"
    assert {f.arbitration_id for f in frames} >= {0x020, 0x080, 0x100, 0x140, 0x180}
