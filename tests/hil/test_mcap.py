"""Issue 45, finding 4: a HIL run as MCAP, opened with the ``mcap`` reader (every channel with its
schema, as many tick and frame messages as the service's own files hold, a SceneUpdate a tick
with the 6 bars and 24 cables), and the live Foxglove server of ``sim.hil`` spoken to with the
Foxglove WebSocket protocol (``foxglove.sdk.v1``: serverInfo, advertise, subscribe, then binary
message data: opcode 1, subscription id u32, log time u64, payload)."""

from __future__ import annotations

import base64
import json
import struct
import subprocess
import sys
import time
from dataclasses import dataclass

import pytest

pytest.importorskip("dartpy")
pytest.importorskip("foxglove")
mcap_reader = pytest.importorskip("mcap.reader")

from onboard import mcap_export as mx  # noqa: E402
from onboard.telemetry import latest_run  # noqa: E402
from tests.foxglove_decode import message_class as _scene_class  # noqa: E402


def test_a_hil_run_as_mcap_has_every_tick_frame_and_a_scene_a_tick(tmp_path):
    from sim.hil import run_hil

    run_hil(seconds=3.0, bundle="gps-sync-flat-normal", out_dir=tmp_path, mcap=True)
    run = latest_run(tmp_path / "telemetry")
    ticks = (run / "ticks.jsonl").read_text().splitlines()
    frames = (run / "bus.log").read_text().splitlines()
    with open(tmp_path / "run.mcap", "rb") as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        counts = {summary.channels[i].topic: n
                  for i, n in summary.statistics.channel_message_counts.items()}  # fmt: skip
        for ch in summary.channels.values():  # every channel has its schema
            schema = summary.schemas[ch.schema_id]
            assert schema.name and schema.data, ch.topic
        assert counts[mx.TOPIC_TICK] == len(ticks) == 30
        assert counts[mx.TOPIC_RAW] == len(frames) == counts[mx.TOPIC_DECODED]
        assert counts[mx.TOPIC_SCENE] == len(ticks)
        scene_schema = next(summary.schemas[c.schema_id] for c in summary.channels.values()
                            if c.topic == mx.TOPIC_SCENE)  # fmt: skip
        assert scene_schema.name == "foxglove.SceneUpdate"
        SceneUpdate = _scene_class(scene_schema)
        scenes = [SceneUpdate.FromString(m.data)
                  for _, ch, m in reader.iter_messages(topics=[mx.TOPIC_SCENE])]  # fmt: skip
        first_tick = next(m for _, _, m in reader.iter_messages(topics=[mx.TOPIC_TICK]))
    assert len(scenes) == 30
    for s in scenes:
        ent = {e.id: e for e in s.entities}
        assert len(ent["bars"].lines[0].points) == 12  # 6 bars, two ends each
        assert len(ent["cables"].lines[0].points) == 48 and len(ent["cables"].lines[0].colors) == 48
        assert len(ent["bottom_face"].triangles[0].points) == 3 and "heading" in ent
    # on the run's wall-clock epoch, as the bus log (issue 45, finding 4)
    assert abs(first_tick.log_time / 1e9 - time.time()) < 3600


def test_the_converter_turns_an_old_run_into_mcap_with_the_estimate_and_no_true_scene(tmp_path):
    from sim.hil import run_hil

    run_hil(seconds=1.0, bundle="gps-sync-flat-normal", out_dir=tmp_path, transport="virtual")
    run = latest_run(tmp_path / "telemetry")
    r = subprocess.run([sys.executable, "-m", "onboard.mcap_export", str(run)],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert f"{mx.TOPIC_TICK}=10" in r.stdout and f"{mx.TOPIC_SCENE}=" not in r.stdout
    ticks = [json.loads(t) for t in (run / "ticks.jsonl").read_text().splitlines()]
    believed = [t for t in ticks if t.get("mu") is not None]
    assert believed and f"{mx.TOPIC_ESTIMATE}={len(believed)}" in r.stdout
    with open(run / "run.mcap", "rb") as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        ch = next(c for c in summary.channels.values() if c.topic == mx.TOPIC_ESTIMATE)
        SceneUpdate = _scene_class(summary.schemas[ch.schema_id])
        scenes = [SceneUpdate.FromString(m.data)
                  for _, _, m in reader.iter_messages(topics=[mx.TOPIC_ESTIMATE])]  # fmt: skip
    for s, tick in zip(scenes, believed, strict=True):
        ent = {e.id: e for e in s.entities}
        assert {e.frame_id for e in s.entities} == {mx.ESTIMATE_FRAME_ID}
        assert len(ent["bars"].lines[0].points) == 12 and len(ent["cables"].lines[0].colors) == 48
        face = ent["bottom_face"].triangles[0].points
        assert max(abs(p.z) for p in face) < 1e-9  # the believed face lies on the ground
        assert sorted(p.x for p in face) == pytest.approx(
            sorted(mx.resting_on(tick["mu"])[i, 0] for i in _faces()[tick["mu"]])
        )
    bad = subprocess.run([sys.executable, "-m", "onboard.mcap_export", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "holds no service run" in bad.stderr


def _faces():
    from onboard.robot.topology import topology

    return topology().faces


def test_sim_hil_streams_live_ticks_to_a_foxglove_websocket_client(tmp_path):
    pytest.importorskip("websockets")
    from websockets.sync.client import connect

    proc = subprocess.Popen(
        [sys.executable, "-m", "sim.hil", "--seconds", "30", "--transport", "virtual", "--no-mcap",
         "--foxglove-port", "0", "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        where = tmp_path / "foxglove.json"
        deadline = time.monotonic() + 60
        while not where.is_file() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert where.is_file(), proc.communicate(timeout=30)
        port = json.loads(where.read_text())["port"]
        assert json.loads(where.read_text())["host"] == "127.0.0.1"
        got: list[dict] = []
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                     open_timeout=10) as ws:  # fmt: skip
            ops = []
            deadline = time.monotonic() + 60
            while len(got) < 5 and time.monotonic() < deadline:
                m = ws.recv(timeout=30)
                if isinstance(m, str):
                    d = json.loads(m)
                    ops.append(d["op"])
                    if d["op"] == "advertise":
                        ids = {c["topic"]: c["id"] for c in d["channels"]}
                        sub = [{"id": 1, "channelId": ids[mx.TOPIC_TICK]}]
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": sub}))
                else:
                    assert m[0] == 1 and struct.unpack_from("<I", m, 1)[0] == 1
                    got.append(json.loads(m[13:]))
        assert ops[0] == "serverInfo" and "advertise" in ops
        assert len(got) == 5 and all("period" in g and "com_m" in g for g in got)
        periods = [g["period"] for g in got]
        assert periods == sorted(periods) and len(set(periods)) == 5  # live, in order
    finally:
        proc.terminate()
        proc.communicate(timeout=60)


@dataclass
class _Schema:  # what _scene_class reads of an MCAP schema, from a WebSocket advertisement
    name: str
    data: bytes


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_the_service_streams_its_tick_records_live_and_runs_without_a_port_it_cannot_take(
    tmp_path, caplog
):
    pytest.importorskip("websockets")
    import socket

    from websockets.sync.client import connect

    import onboard.service as service
    from onboard.config import parse_config

    def svc_on(port: int) -> service.Service:
        return service.Service(parse_config(
            f'[bus]\ninterface = "virtual"\n[files]\nbundle = "gps-sync-flat-normal"\n'
            f'[telemetry]\ndir = "{tmp_path / "tel"}"\nbus_log = false\nfoxglove_port = {port}\n'
        ))  # fmt: skip

    port = _free_port()
    svc = svc_on(port)
    try:
        assert svc.live is not None and svc.live.port == port
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                     open_timeout=10) as ws:  # fmt: skip
            got = None
            got_by: dict[int, list[bytes]] = {3: [], 4: []}
            deadline = time.monotonic() + 30
            while got is None and time.monotonic() < deadline:
                m = ws.recv(timeout=10)
                if isinstance(m, str) and json.loads(m)["op"] == "advertise":
                    channels = {c["topic"]: c for c in json.loads(m)["channels"]}
                    sub = [{"id": 3, "channelId": channels[mx.TOPIC_TICK]["id"]},
                           {"id": 4, "channelId": channels[mx.TOPIC_ESTIMATE]["id"]}]  # fmt: skip
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": sub}))
                    time.sleep(0.3)
                    svc.telemetry.line({"t": 0.1, "tick": 1, "hold": False})  # no face yet
                    svc.telemetry.line({"t": 0.2, "tick": 2, "hold": False, "mu": 7,
                                        "measured_m": [0.9] * 23 + [None]})  # fmt: skip
                elif isinstance(m, bytes):
                    sub_id = struct.unpack_from("<I", m, 1)[0]
                    got_by[sub_id].append(m[13:])
                    if len(got_by[3]) == 2 and got_by[4]:
                        got = got_by
        assert got is not None
        assert json.loads(got[3][0]) == {"t": 0.1, "tick": 1, "hold": False}
        assert len(got[4]) == 1  # the belief of the tick with a bottom face, only
        est = channels[mx.TOPIC_ESTIMATE]
        assert est["schemaName"] == "foxglove.SceneUpdate" and est["encoding"] == "protobuf"
        scene = _scene_class(_Schema(est["schemaName"], base64.b64decode(est["schema"])))
        ent = {e.id: e for e in scene.FromString(got[4][0]).entities}
        assert len(ent["bottom_face"].triangles[0].points) == 3
        grey = ent["cables"].lines[0].colors[-1]  # the cable without a reading
        assert (grey.r, grey.g, grey.b) == pytest.approx((0.6, 0.6, 0.6))
        # the same port again, taken: one error line, the service runs without a live view
        with socket.socket() as busy:
            busy.bind(("127.0.0.1", other := _free_port()))
            busy.listen()
            second = svc_on(other)
            assert second.live is None
            assert any("no live Foxglove server" in r.getMessage() for r in caplog.records)
            second.io.close()
            second.telemetry.close(timeout_s=1.0)
    finally:
        svc.io.close()
        svc.telemetry.close(timeout_s=1.0)
        svc.live.close()


def test_a_rendered_trial_as_mcap_has_its_terrain_waypoints_and_a_scene_a_frame(tmp_path):
    from sim.render import main

    out = tmp_path / "trial.mcap"
    assert main(["--terrain", "rough", "--seconds", "1", "--seed", "1000003", "--out",
                 str(tmp_path / "t.png"), "--mcap", str(out), "--no-progress"]) == 0  # fmt: skip
    with open(out, "rb") as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        (ch,) = summary.channels.values()
        SceneUpdate = _scene_class(summary.schemas[ch.schema_id])
        scenes = [SceneUpdate.FromString(m.data) for _, _, m in reader.iter_messages()]
    ground = {e.id: e for e in scenes[0].entities}["terrain"].triangles[0]
    assert len(ground.indices) >= 3 * 100 and len(ground.points) > 50  # the Rough mesh around it
    robots = scenes[1:]
    assert len(robots) == 6  # 1 s at 10 Hz, every 2nd step kept, and the first
    assert all({"bars", "cables", "bottom_face", "waypoints"} <= {e.id for e in s.entities}
               for s in robots)  # fmt: skip
