"""End-to-end protection (``onboard.bus.e2e``) and the module firmware's reference behaviour
(``sim.module_firmware``), without a simulator."""

from __future__ import annotations

import can
import numpy as np
import pytest

from onboard.bus import codec, e2e
from onboard.constants import ID_ESTOP, ID_HEARTBEAT, ID_MOTOR_CMD, N_MOTOR_FRAMES, ONBOARD_SOURCE
from sim.module_firmware import CMD_TIMEOUT_S, HEARTBEAT_TIMEOUT_S, ModuleFirmware


def test_crc8_is_sae_j1850():
    # the check value of CRC-8/SAE-J1850 (AUTOSAR Crc_CalculateCRC8) for "123456789"
    assert e2e.crc8(b"123456789") == 0x4B
    assert e2e.crc8(b"") == 0x00


def test_every_commanding_frame_is_protected_and_a_flipped_bit_is_caught():
    frames = codec.encode_motor_cmds(np.linspace(-5, 5, 24), np.zeros(24, bool), 9)
    frames += [codec.encode_heartbeat(1, 77, 0), codec.encode_estop(True, 7, 3)]
    for f in frames:
        data = bytes(f.data)
        assert e2e.check(f.arbitration_id, data)
        for bit in range(8 * len(data)):
            bad = bytearray(data)
            bad[bit // 8] ^= 1 << (bit % 8)
            assert not e2e.check(f.arbitration_id, bytes(bad)), (f, bit)
        # the data ID: the same bytes on another identifier do not check
        assert not e2e.check(f.arbitration_id ^ 0x001, data)


def test_counter_check_accepts_progress_and_rejects_repeats_and_jumps():
    fid = ID_MOTOR_CMD
    chk = e2e.CounterCheck()

    def frame(c):
        return e2e.protect(fid, bytes(6), c)

    assert chk.verdict(fid, frame(5)) is e2e.Verdict.OK  # first: synchronises
    assert chk.verdict(fid, frame(6)) is e2e.Verdict.OK
    assert chk.verdict(fid, frame(6)) is e2e.Verdict.REPEATED
    assert chk.verdict(fid, frame(9)) is e2e.Verdict.OK  # two lost: still accepted
    assert chk.verdict(fid, frame(14)) is e2e.Verdict.WRONG_SEQUENCE
    assert chk.verdict(fid, frame(15)) is e2e.Verdict.OK  # resynchronised on 14
    assert chk.verdict(fid, frame(0)) is e2e.Verdict.OK  # wraps at 16
    assert chk.verdict(fid, b"\x00" * 7 + b"\x01") is e2e.Verdict.BAD_CRC


def _run(fw: ModuleFirmware, t: float, counter: int, v: float = 2.0) -> int:
    """One period of a healthy onboard service: a heartbeat and every motor command."""
    fw.take(codec.encode_heartbeat(1, counter, 0), t)
    frames = codec.encode_motor_cmds(np.full(24, v), np.zeros(24, bool), counter)
    return sum(fw.take(f, t) for f in frames)


def test_modules_take_the_services_commands():
    fw = ModuleFirmware()
    assert fw.stopped(0.0).all()  # nothing heard yet
    for k in range(10):
        assert _run(fw, 0.02 * k, k) == N_MOTOR_FRAMES
    assert not fw.stopped(0.18).any() and np.allclose(fw.omega_cmd, 2.0)


def test_modules_reject_commands_without_valid_protection():
    fw = ModuleFirmware()
    _run(fw, 0.0, 0)
    raw = can.Message(
        arbitration_id=ID_MOTOR_CMD, data=(1000).to_bytes(2, "little") * 4, is_extended_id=False
    )
    assert not fw.take(raw, 0.02)  # the layout of a node that does not speak E2E
    assert fw.rejected[:3].all() and fw.rejected_frames == 1
    stale = codec.encode_motor_cmds(np.full(24, 9.0), np.zeros(24, bool), 0)
    assert not fw.take(stale[0], 0.02)  # a replayed frame: the same counter again
    assert np.allclose(fw.omega_cmd, 2.0)
    assert fw.take_status()[:3].all() and not fw.take_status().any()  # status bit, once


def test_modules_hold_when_valid_commands_stop():
    fw = ModuleFirmware()
    for k in range(5):
        _run(fw, 0.02 * k, k)
    t = 0.08
    fw.take(codec.encode_heartbeat(1, 5, 0), t + 0.02)  # heartbeats go on, commands do not
    assert not fw.stopped(t + CMD_TIMEOUT_S - 1e-6).any()
    assert fw.stopped(t + CMD_TIMEOUT_S + 1e-3).all()
    # after the timeout the counter check starts again: any counter synchronises
    frames = codec.encode_motor_cmds(np.full(24, 1.0), np.zeros(24, bool), 12)
    assert all(fw.take(f, t + 0.2) for f in frames)


def test_modules_stop_without_a_valid_heartbeat():
    fw = ModuleFirmware()
    _run(fw, 0.0, 0)
    forged = can.Message(
        arbitration_id=ID_HEARTBEAT, data=bytes([1, 5, 0, 0, 1, 0]), is_extended_id=False
    )
    for k in range(1, 30):
        t = 0.02 * k
        fw.take(forged, t)  # a heartbeat without a valid CRC does not keep them alive
        for f in codec.encode_motor_cmds(np.full(24, 1.0), np.zeros(24, bool), k):
            fw.take(f, t)
    assert fw.stopped(0.02 * 29).all() and 0.02 * 29 > HEARTBEAT_TIMEOUT_S


def test_an_estop_latches_per_source():
    fw = ModuleFirmware()
    _run(fw, 0.0, 0)
    fw.take(codec.encode_estop(True, 7), 0.02)
    assert fw.stopped(0.02).all()
    fw.take(codec.encode_estop(False, 9), 0.04)  # another node's release
    assert fw.estop_sources == {7}
    bad = bytearray(codec.encode_estop(False, 7).data)
    bad[-1] ^= 0xFF
    fw.take(
        can.Message(arbitration_id=ID_ESTOP, data=bytes(bad), is_extended_id=False), 0.06
    )  # a corrupt release
    assert fw.estop_sources == {7}
    corrupt_stop = can.Message(
        arbitration_id=ID_ESTOP, data=bytes([1, 3, 0, 0]), is_extended_id=False
    )
    fw.take(corrupt_stop, 0.06)  # a stop is honoured whatever its CRC
    assert fw.estop_sources == {3, 7}
    fw.take(codec.encode_estop(False, 7), 0.08)
    assert fw.estop_sources == {3}
    fw.take(codec.encode_estop(False, 9, release_all=True), 0.1)  # only the onboard service's
    assert fw.estop_sources == {3}
    fw.take(codec.encode_estop(False, ONBOARD_SOURCE, release_all=True), 0.1)
    assert fw.estop_sources == set()


@pytest.mark.parametrize("dlc", [0, 3, 7])
def test_a_malformed_command_frame_is_rejected(dlc):
    fw = ModuleFirmware()
    _run(fw, 0.0, 0)
    msg = can.Message(arbitration_id=ID_MOTOR_CMD + 1, data=bytes(dlc), is_extended_id=False)
    assert not fw.take(msg, 0.02)
    assert fw.rejected[3:6].all()
