"""Short versions of the flood benchmark and the HIL fuzz run (``sim.bench_onboard --flood``,
``sim.fuzz``), asserting issue 15's targets; the full-length runs are marked slow."""

from __future__ import annotations

import pytest

pytest.importorskip("dartpy")

from onboard.telemetry import latest_run  # noqa: E402
from sim.bench_onboard import recorded_periods  # noqa: E402
from sim.bus_flood import LINE_RATE_FRAMES_S, flood  # noqa: E402
from sim.fuzz import fuzz_hil  # noqa: E402
from sim.hil import run_hil  # noqa: E402
from sim.physics.params import system  # noqa: E402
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


def _skip_if_the_machine_misses_its_own_deadlines(m):
    """A loaded machine (2 cores, load 9-12) misses the service's deadlines with no flood at all:
    then the flood's numbers say nothing, and the test says so instead of failing."""
    if not (m["lead_on_time_share"] >= 0.9 and m["lead_max_ping_gap_s"] < 0.25):
        pytest.skip(
            f"the machine keeps no deadlines before the flood: {m['lead_on_time_share']:.0%} of "
            f"control ticks on time, pings {m['lead_max_ping_gap_s']:.2f} s apart"
        )


def test_flood_at_line_rate_short(tmp_path):
    m = _flood(tmp_path, 2.0, 3.0, 3.0)
    _skip_if_the_machine_misses_its_own_deadlines(m)
    assert m["frames_in"] > 0.8 * LINE_RATE_FRAMES_S * 3.0, m
    assert m["on_time_share"] >= 0.9, m
    assert m["max_ping_gap_s"] <= 0.5, m
    assert m["recovery_s"] <= 1.0, m


@pytest.mark.slow
def test_flood_at_line_rate_for_ten_seconds(tmp_path):
    m = _flood(tmp_path, 5.0, 10.0, 4.0)
    _skip_if_the_machine_misses_its_own_deadlines(m)
    assert m["on_time_share"] >= 0.95 and m["max_ping_gap_s"] <= 0.5 and m["recovery_s"] <= 1.0, m


def test_fuzzed_frames_through_the_hil_short(tmp_path):
    r = fuzz_hil(3000, 6.0, tmp_path)
    assert r.tracebacks == 0 and r.contiguous, r
    assert r.control_ticks >= 55 and r.bad_frames > 100, r
    # garbage is not a foreign command: only a frame the modules would act on is (a random
    # 8-byte HEARTBEAT passes its CRC and counter nibble about once in 4,096)
    assert r.foreign_frames <= 3, r
    assert r.modules_rejected > 0, r


@pytest.mark.slow
def test_a_hundred_thousand_fuzzed_frames_through_the_hil(tmp_path):
    r = fuzz_hil(100_000, 60.0, tmp_path)
    assert r.tracebacks == 0 and r.contiguous and r.rss_growth_mib < 5.0, r


def test_the_flood_line_is_read_off_the_ticks_and_pings():
    """``flood_metrics`` on a made-up service: ticks every 0.1 s of its own clock (which
    started 0.5 s after the replay), 2 s lead, a 3 s flood during which every other tick is
    30 ms late and the last second is held, on time again 0.4 s after it."""
    from sim.bus_flood import FloodWindow, flood_metrics

    start = 100.0  # the replay's first period, monotonic
    ticks, pings = [], []
    for k in range(80):
        t = 0.1 * k
        mono = start + 0.5 + t
        in_flood = 2.0 <= mono - start < 5.0
        ticks.append({
            "t": t,
            "late_ms": 30.0 if in_flood and k % 2 else 0.0,
            "hold": 4.0 <= mono - start < 5.4,
        })  # fmt: skip
        pings.append(mono)
    m = flood_metrics(ticks, pings, FloodWindow(start, 2.0, 3.0, 9009.0))
    assert m["control_ticks_in_flood"] == m["expected_ticks"] == 30
    assert m["on_time_share"] == 0.5
    assert m["held_ticks_in_flood"] == 10
    assert abs(m["recovery_s"] - 0.4) < 1e-6
    assert abs(m["max_ping_gap_s"] - 0.1) < 1e-6
