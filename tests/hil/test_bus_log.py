"""Issue 19, findings 2 and 3: the demo's raw bus log opened with the CAN world's own tools. It
replays with python-can at its recorded speed (``can.LogReader`` + ``can.MessageSync``, what
``python -m can.player`` does), on one monotonic clock, with the service's own frames marked as
transmitted, every frame the service saw or sent is in it, and cantools decodes every frame
against the DBC with the hold sentinel and the heartbeat state shown by name."""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest

from onboard.bus import codec
from onboard.bus.codec import COMMAND_IDS
from onboard.telemetry import latest_run
from sim.hil import run_hil

BUNDLE = str(Path(__file__).resolve().parents[2] / "models" / "gps-sync-flat-normal")


@pytest.fixture(scope="module")
def demo_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo")
    res = run_hil(seconds=2.0, bundle=BUNDLE, transport="tcp", out_dir=out)
    return latest_run(out / "telemetry") / "bus.log", res.service


def test_the_log_is_on_one_clock_with_tx_marked_and_complete(demo_log):
    path, summary = demo_log
    frames = list(can.LogReader(str(path)))
    stamps = [f.timestamp for f in frames]
    assert all(b >= a for a, b in zip(stamps, stamps[1:], strict=False)), "one monotonic clock"
    assert 1.9 <= stamps[-1] - stamps[0] <= 2.1, (stamps[0], stamps[-1])
    # on the wall clock's epoch (issue 45, finding 4), not from 0: the run's clock epoch + t
    import json

    epoch = json.loads((path.parent / "run.json").read_text())["clock_epoch_unix_s"]
    assert abs(epoch - time.time()) < 3600 and epoch - 0.1 <= stamps[0] <= epoch + 1.0
    tx = [f for f in frames if not f.is_rx]
    assert tx and all(f.arbitration_id in COMMAND_IDS for f in tx), "the service's frames are TX"
    assert all(f.arbitration_id not in COMMAND_IDS for f in frames if f.is_rx)
    assert summary["bus_log_dropped"] == 0
    assert len(tx) == summary["frames_out"] and len(frames) - len(tx) == summary["frames_in"]
    assert {f.channel for f in frames} == {"tcp"}  # the interface: the hub's port is not a name


def test_the_log_converts_to_asc_dated_today(demo_log, tmp_path):
    """Issue 45, finding 4: python-can's ASC is dated the day of the run (was 1970)."""
    import datetime as dt

    path, _ = demo_log
    asc = tmp_path / "bus.asc"
    with can.ASCWriter(str(asc)) as w:
        for msg in can.LogReader(str(path)):
            w.on_message_received(msg)
    (block,) = [x for x in asc.read_text().splitlines() if x.startswith("Begin Triggerblock ")]
    assert str(dt.date.today().year) in block and "1970" not in block, block  # the first frame's


def test_log2asc_writes_one_header(demo_log):
    """can-utils' ``log2asc`` wrote its header once per frame of the first second while the
    stamps started at 0 (its start time is 'unset' while the seconds are 0)."""
    import shutil
    import subprocess

    path, _ = demo_log
    if shutil.which("log2asc") is None:
        pytest.skip("can-utils' log2asc is not installed here")
    out = subprocess.run(
        ["log2asc", "-I", str(path), "tcp"], capture_output=True, text=True, timeout=60
    ).stdout
    assert sum(line.startswith("date ") for line in out.splitlines()) == 1


def test_the_log_replays_at_recorded_speed_and_decodes_by_name(demo_log):
    path, _ = demo_log
    db = codec.database()
    sent = 0
    names: set[str] = set()
    with (
        can.Bus(interface="virtual", channel="replay", receive_own_messages=False) as tx,
        can.Bus(interface="virtual", channel="replay") as rx,
    ):
        t0 = time.perf_counter()
        for msg in can.MessageSync(can.LogReader(str(path)), timestamps=True):
            tx.send(msg)
            sent += 1
            got = rx.recv(timeout=1.0)
            assert got is not None and got.arbitration_id == msg.arbitration_id
            decoded = db.decode_message(got.arbitration_id, bytes(got.data), decode_choices=True)
            names |= {
                f"{k.split('_')[0]}={v}"
                for k, v in decoded.items()
                if not isinstance(v, int | float)
            }
        wall = time.perf_counter() - t0
    recorded = [f.timestamp for f in can.LogReader(str(path))]
    assert sent == len(recorded)
    span = recorded[-1] - recorded[0]
    assert 0.9 * span <= wall <= 1.5 * span + 0.5, (wall, span)  # paced by the recorded stamps
    assert "velocity=HOLD" in names, "the hold sentinel decodes as its named value"
    assert {"state=INIT", "state=RUN"} <= names, "the heartbeat states decode by name"


def test_every_telemetry_record_follows_the_schema(demo_log):
    """Issue 19, finding 9: versioned records, the same keys on every tick, checked against
    the JSON Schema in docs/."""
    import json

    import jsonschema

    schema = json.loads(
        (Path(__file__).resolve().parents[2] / "docs" / "telemetry.schema.json").read_text()
    )
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    path, _ = demo_log
    records = [json.loads(x) for x in (path.parent / "ticks.jsonl").read_text().splitlines()]
    assert len(records) >= 19
    for rec in records:
        errors = sorted(validator.iter_errors(rec), key=str)
        assert not errors, (rec["tick"], [e.message for e in errors[:3]])
    assert {tuple(r) for r in records} == {tuple(records[0])}, "the same keys in the same order"
    assert any(r["obs"] is not None for r in records) and records[0]["mu"] is None
    assert all(r["stall_kicks"] is None for r in records)  # the demo bundle has no stall rule


def test_a_bundle_stall_rule_reaches_the_telemetry(tmp_path):
    """A bundle with a stall rule (onboard.robot.stall): the service runs it and every record
    counts its kicks (null without a rule: the demo's records above)."""
    import json
    import shutil

    import jsonschema

    bundle = tmp_path / "kicking"
    shutil.copytree(BUNDLE, bundle)
    m = json.loads((bundle / "manifest.json").read_text())
    m["stall"] = {"after_s": 0.2, "kick_s": 0.1, "angle_deg": 45.0}
    (bundle / "manifest.json").write_text(json.dumps(m))
    run_hil(seconds=2.0, bundle=str(bundle), transport="virtual", out_dir=tmp_path / "run")
    ticks = latest_run(tmp_path / "run" / "telemetry") / "ticks.jsonl"
    records = [json.loads(x) for x in ticks.read_text().splitlines()]
    schema = json.loads(
        (Path(__file__).resolve().parents[2] / "docs" / "telemetry.schema.json").read_text()
    )
    validator = jsonschema.Draft202012Validator(schema)
    assert all(not list(validator.iter_errors(r)) for r in records)
    kicks = [r["stall_kicks"] for r in records if r["mu"] is not None]
    assert kicks and all(k is not None for k in kicks) and max(kicks) >= 1, kicks
    assert kicks == sorted(kicks)  # a count: it only grows between resets
