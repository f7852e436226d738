"""The bus definition, codec and transports (issue 5, part)."""

import time
from pathlib import Path

import can
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.bus import codec
from onboard.bus.dbc_gen import generate
from onboard.bus.tcphub import Hub, TcpHubBus
from onboard.bus.transport import BusConfig, open_bus
from onboard.constants import HOLD_VELOCITY, N_MOTOR_FRAMES


def test_dbc_is_generated_and_in_sync():
    path = Path(codec.__file__).with_name("superball.dbc")
    assert path.read_bytes().decode() == generate(), (  # cantools writes CRLF line ends
        "run: python -m onboard.bus.dbc_gen > onboard/bus/superball.dbc"
    )
    assert len(codec.database().messages) == 2 + N_MOTOR_FRAMES + 3 * 24
    assert N_MOTOR_FRAMES == 8


def test_worst_case_bus_load_is_under_half():
    load, rows = codec.bus_load()
    assert 0.05 < load < 0.5
    assert all(bits <= 135 for _, _, bits in rows)


def test_round_trips():
    f = codec.encode_state(5, 123.4567, -2.5, 0b11, 300)
    d = codec.decode(f)
    assert d.kind == "state" and d.module == 5
    assert abs(d.values["encoder_angle"] - 123.4567) < 1e-4 and d.values["counter"] == 300 % 256
    d = codec.decode(codec.encode_accel(23, np.array([0.1, -9.8, 3.0]), 1))
    assert d.kind == "accel" and d.module == 23 and abs(d.values["ay"] + 9.8) < 0.002
    d = codec.decode(codec.encode_gyro(0, np.array([1.0, 2.0, -3.0]), 2))
    assert d.kind == "gyro" and abs(d.values["gz"] + 3.0) < 0.001
    frames = codec.encode_motor_cmds(np.arange(24) * 0.1, np.arange(24) % 5 == 0, 3)
    assert len(frames) == 8
    vals = {}
    for fr in frames:
        vals.update(codec.decode(fr).values)
    assert vals["velocity_00"] == HOLD_VELOCITY and abs(vals["velocity_03"] - 0.3) < 0.01
    hb = codec.decode(codec.encode_heartbeat(1, 70000, 3))
    assert hb.kind == "heartbeat" and hb.values["tick"] == 70000 % 65536
    assert codec.decode(codec.encode_estop(True)).values["active"] == 1
    assert codec.decode(codec.encode_state(5, 0.0, 0.0, 0b1010001, 0)).values["status"] == 0b1010001


def test_third_party_decoders_see_named_values():
    """cantools' own decoding (what ``cantools decode`` prints) names the hold sentinel, the
    heartbeat state and each status bit."""
    db = codec.database()
    frames = codec.encode_motor_cmds(np.full(24, 0.5), np.arange(24) == 0, 3)
    cmd = db.decode_message(frames[0].arbitration_id, bytes(frames[0].data))
    assert str(cmd["velocity_00"]) == "HOLD" and cmd["velocity_01"] == 0.5
    hb = codec.encode_heartbeat(2, 9, 0)
    assert str(db.decode_message(hb.arbitration_id, bytes(hb.data))["state"]) == "HOLD"
    st = codec.encode_state(3, 1.0, 0.0, 0b10001, 7)
    bits = db.decode_message(st.arbitration_id, bytes(st.data))
    assert bits["motor_enabled"] == 1 and bits["estop_latched"] == 1 and bits["fault_imu"] == 0
    assert db.get_message_by_name("STATE_03").cycle_time == 20


def test_out_of_range_and_nan_values_are_clipped_not_raised():
    d = codec.decode(codec.encode_accel(1, np.array([np.nan, 1e9, -1e9]), 0))
    assert d.values["ax"] == 0.0 and d.values["ay"] > 65 and d.values["az"] < -65
    frames = codec.encode_motor_cmds(np.full(24, np.inf), np.zeros(24, bool), 0)
    assert all(isinstance(codec.decode(f), codec.Decoded) for f in frames)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.floats(allow_nan=True, allow_infinity=True),
            st.floats(-400.0, 400.0),
            st.integers(-33000, 33000).map(lambda r: r * 0.01),  # on and next to the grid
            st.integers(-66000, 66000).map(lambda r: r * 0.005),  # halfway between raw values
        ),
        min_size=24,
        max_size=24,
    ),
    st.lists(st.booleans(), min_size=24, max_size=24),
    st.integers(0, 1000),
)
def test_packed_motor_cmds_equal_cantools_encoding(velocity, hold, counter):
    v, h = np.array(velocity), np.array(hold)
    fast = codec.encode_motor_cmds(v, h, counter)
    ref = codec.encode_motor_cmds_cantools(v, h, counter)
    assert codec._motor_cmd_scale() == 0.01  # the packed path is the one under test
    assert [(f.arbitration_id, bytes(f.data), f.is_extended_id) for f in fast] == [
        (f.arbitration_id, bytes(f.data), f.is_extended_id) for f in ref
    ]


def test_bad_frames_come_back_as_reasons():
    cases = [
        (
            can.Message(arbitration_id=0x7FF, data=b"\0" * 8, is_extended_id=False),
            "unknown identifier",
        ),
        (can.Message(arbitration_id=0x103, data=b"\0" * 3, is_extended_id=False), "length 3"),
        (can.Message(arbitration_id=0x103, data=b"\0" * 8, is_extended_id=True), "extended"),
        (can.Message(arbitration_id=0x103, is_error_frame=True), "error frame"),
        (can.Message(arbitration_id=0x103, is_remote_frame=True, is_extended_id=False), "remote"),
    ]
    for msg, reason in cases:
        out = codec.decode(msg)
        assert isinstance(out, codec.BadFrame) and reason in out.reason


@settings(max_examples=500, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans())
def test_fuzzed_frames_never_raise(fid, data, ext):
    out = codec.decode(can.Message(arbitration_id=fid, data=data, is_extended_id=ext))
    assert isinstance(out, codec.Decoded | codec.BadFrame)
    if isinstance(out, codec.Decoded):
        assert all(np.isfinite(v) for v in out.values.values())


def test_tcp_hub_relays_in_order_between_clients():
    hub = Hub().start()
    try:
        a, b = TcpHubBus(channel=hub.port), TcpHubBus(channel=hub.port)
        time.sleep(0.05)
        for i in range(100):
            a.send(codec.encode_state(i % 24, float(i), 0.0, 0, i))
        a.send_many([codec.encode_state(i % 24, float(i), 0.0, 0, i) for i in range(100, 200)])
        got = [b.recv(1.0) for _ in range(200)]
        assert [codec.decode(m).values["encoder_angle"] for m in got] == [
            float(i) for i in range(200)
        ]
        assert b.recv(0.05) is None  # a does not hear itself through b, and nothing extra arrives
        a.shutdown()
        b.shutdown()
    finally:
        hub.close()


def test_busio_sends_a_batch_in_one_write_and_counts_a_failed_batch():
    from onboard.busio import BusIO

    class Batching:
        def __init__(self, fail):
            self.fail, self.writes = fail, []

        def send_many(self, msgs):
            if self.fail:
                raise can.CanOperationError("hub gone")
            self.writes.append(list(msgs))

    logged = []
    from onboard.sensing import SensorTable

    io = BusIO(
        BusConfig("virtual", "t-batch"),
        SensorTable(),
        bus_logger=lambda *frame: logged.append(frame),
        now=lambda: 7.0,
    )
    msgs = [codec.encode_heartbeat(1, i, 0) for i in range(3)]
    io.bus = Batching(fail=False)
    assert io.send(msgs, 12.5)
    assert io.bus.writes == [msgs] and io.frames_out == 3
    assert logged == [(7.0, m.arbitration_id, bytes(m.data), 0, False) for m in msgs]
    assert all(m.timestamp == 12.5 for m in msgs)
    io.bus = Batching(fail=True)
    assert not io.send(msgs, 13.0)
    assert io.send_errors == 3 and io.frames_out == 3 and "hub gone" in io.last_error
    io.bus = None


def test_virtual_transport_by_configuration():
    a = open_bus(BusConfig("virtual", "t-virt"))
    b = open_bus(BusConfig("virtual", "t-virt"))
    try:
        a.send(codec.encode_heartbeat(1, 2, 0))
        assert codec.decode(b.recv(1.0)).kind == "heartbeat"
    finally:
        a.shutdown()
        b.shutdown()
    import pytest

    with pytest.raises(ValueError):
        BusConfig("pcan")
