"""Issue 45, finding 5: a run that sat in safe hold says so on its result line (it printed
``holds=0``: holds counted entries into hold after a run), and ``ticks`` (10 Hz control) and
``pid_ticks`` (50 Hz) are named apart."""

from __future__ import annotations

import pytest

pytest.importorskip("dartpy")


def test_a_run_held_from_its_start_says_held_and_for_what(tmp_path):
    from sim.hil import run_hil

    res = run_hil(seconds=2.0, bundle="gps-sync-flat-normal", out_dir=tmp_path,
                  transport="virtual", silent={7})  # fmt: skip
    line = res.line()
    assert res.ticks == 20 and res.hold_ticks >= 15, line  # module 7 never speaks: held
    assert " held_for=stale" in line and f"held={res.hold_ticks}" in line
    pid = int(line.split("pid_ticks=")[1].split()[0])
    assert 90 <= pid <= 101  # the 50 Hz PID's ticks, not the control ticks


def test_a_run_that_flies_says_held_0(tmp_path):
    from sim.hil import run_hil

    res = run_hil(seconds=2.0, bundle="gps-sync-flat-normal", out_dir=tmp_path, transport="virtual")
    assert res.ticks == 20 and res.hold_ticks <= 1 and "held_for" not in res.line(), res.line()
