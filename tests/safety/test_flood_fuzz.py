"""Short versions of the flood benchmark and the HIL fuzz run (``sim.bench_onboard --flood``,
``sim.fuzz``), asserting issue 15's targets; the full-length runs are marked slow."""

from __future__ import annotations

import pytest

pytest.importorskip("dartpy")

from onboard.telemetry import latest_run  # noqa: E402
from sim.bench_onboard import LINE_RATE_FRAMES_S, flood, recorded_periods  # noqa: E402
from sim.fuzz import fuzz_hil  # noqa: E402
from sim.hil import run_hil  # noqa: E402
from sim.params import system  # noqa: E402
from tests.safety.rig import BUNDLE  # noqa: E402


def _flood(tmp_path, lead_s, flood_s, tail_s):
    need = lead_s + flood_s + tail_s
    run_hil(seconds=need + 1.0, bundle=str(BUNDLE), transport="tcp", out_dir=tmp_path / "rec")
    periods = recorded_periods(latest_run(tmp_path / "rec" / "telemetry") / "bus.log")
    out = tmp_path / "flood"
    out.mkdir()
    rate = system("normal").rate_m_s
    return flood(
        periods, str(BUNDLE), out, rate, LINE_RATE_FRAMES_S, flood_s, lead_s=lead_s, tail_s=tail_s
    )


def test_flood_at_line_rate_short(tmp_path):
    m = _flood(tmp_path, 2.0, 3.0, 3.0)
    assert m["frames_in"] > 0.8 * LINE_RATE_FRAMES_S * 3.0, m
    assert m["on_time_share"] >= 0.9, m
    assert m["max_ping_gap_s"] <= 0.5, m
    assert m["recovery_s"] <= 1.0, m


@pytest.mark.slow
def test_flood_at_line_rate_for_ten_seconds(tmp_path):
    m = _flood(tmp_path, 5.0, 10.0, 4.0)
    assert m["on_time_share"] >= 0.95 and m["max_ping_gap_s"] <= 0.5 and m["recovery_s"] <= 1.0, m


def test_fuzzed_frames_through_the_hil_short(tmp_path):
    r = fuzz_hil(3000, 6.0, tmp_path)
    assert r.tracebacks == 0 and r.contiguous, r
    assert r.control_ticks >= 55 and r.foreign_frames > 0 and r.bad_frames > 100, r
    assert r.modules_rejected > 0, r


@pytest.mark.slow
def test_a_hundred_thousand_fuzzed_frames_through_the_hil(tmp_path):
    r = fuzz_hil(100_000, 60.0, tmp_path)
    assert r.tracebacks == 0 and r.contiguous and r.rss_growth_mib < 5.0, r
