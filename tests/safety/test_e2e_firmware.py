"""End-to-end protection (``onboard.bus.e2e``) and the module firmware's reference behaviour
(``sim.hardware.module_firmware``), without a simulator."""

from __future__ import annotations

import can
import numpy as np
import pytest

from onboard.bus import codec, e2e
from onboard.bus.commander import NONCE_IDS, Commander, new_nonce
from onboard.bus.estop import MALFORMED
from onboard.constants import (
    ID_ESTOP,
    ID_HEARTBEAT,
    ID_MOTOR_CMD,
    N_MOTOR_FRAMES,
    ONBOARD_SOURCE,
    HeartbeatState,
)
from sim.hardware.module_firmware import CMD_TIMEOUT_S, HEARTBEAT_TIMEOUT_S, QUIET_S, ModuleFirmware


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
    # a second sender: the same counter with another payload, or a counter that went back
    other = e2e.protect(fid, bytes([1]) + bytes(5), 0)
    assert chk.verdict(fid, other) is e2e.Verdict.CONFLICT
    assert chk.verdict(fid, frame(12)) is e2e.Verdict.CONFLICT
    assert chk.verdict(fid, frame(1)) is e2e.Verdict.OK  # neither moved the stream
    # the run nonce is part of the CRC
    assert e2e.check(fid, e2e.protect(fid, bytes(6), 3, nonce=77), nonce=77)
    assert not e2e.check(fid, e2e.protect(fid, bytes(6), 3, nonce=77), nonce=78)
    assert not e2e.check(fid, e2e.protect(fid, bytes(6), 3, nonce=77))


class _Service:
    """A healthy onboard service's frames, one period at a time (``Commander``, fixed nonce)."""

    def __init__(self, nonce: int = 0x1235) -> None:
        self.cmd = Commander(nonce)
        self.k = 0

    def period(self, fw: ModuleFirmware, t: float, v: float = 2.0, state: int = 1) -> int:
        hb = self.cmd.announce() if self.cmd.heartbeats == 0 else self.cmd.heartbeat(state, 0)
        fw.take(hb, t)
        frames = self.cmd.motor_cmds(np.full(24, v), np.zeros(24, bool), self.k)
        self.k += 1
        return sum(fw.take(f, t) for f in frames)


def _running(n: int = 1) -> tuple[ModuleFirmware, _Service]:
    fw, svc = ModuleFirmware(), _Service()
    assert all(e2e.nonce_changes_crc(fid, svc.cmd.nonce) for fid in NONCE_IDS)
    for k in range(n):
        svc.period(fw, 0.02 * k)
    return fw, svc


def test_a_new_nonce_changes_every_protected_crc():
    assert e2e.nonce_changes_crc(ID_MOTOR_CMD, 0x1235)
    assert not e2e.nonce_changes_crc(ID_MOTOR_CMD, 0x1234)  # one of the 1 in 256 it avoids
    for _ in range(200):
        n = new_nonce()
        assert 1 <= n <= 0xFFFF and all(e2e.nonce_changes_crc(f, n) for f in NONCE_IDS)


def test_modules_take_the_services_commands():
    fw, svc = ModuleFirmware(), _Service()
    assert fw.stopped(0.0).all()  # nothing heard yet
    for k in range(10):
        assert svc.period(fw, 0.02 * k) == N_MOTOR_FRAMES
    assert not fw.stopped(0.18).any() and np.allclose(fw.omega_cmd, 2.0)


def test_modules_follow_a_run_only_from_its_init_heartbeat():
    fw, cmd = ModuleFirmware(), Commander(0x0BAD)
    fw.take(cmd.heartbeat(1, 0), 0.0)  # RUN without an INIT first: not followed
    assert fw.nonce is None
    fw.take(cmd.announce(), 0.02)
    assert fw.nonce == 0x0BAD


def test_modules_reject_commands_without_valid_protection():
    fw, svc = _running()
    raw = can.Message(
        arbitration_id=ID_MOTOR_CMD, data=(1000).to_bytes(2, "little") * 4, is_extended_id=False
    )
    assert not fw.take(raw, 0.02)  # the layout of a node that does not speak E2E
    assert fw.rejected[:3].all() and fw.rejected_frames == 1
    stale = svc.cmd.motor_cmds(np.full(24, 2.0), np.zeros(24, bool), 0)
    assert not fw.take(stale[0], 0.02)  # a replayed frame: the same counter and payload again
    no_nonce = codec.encode_motor_cmds(np.full(24, 9.0), np.zeros(24, bool), 1)
    assert not fw.take(no_nonce[0], 0.02)
    other_run = Commander(0x4321).motor_cmds(np.full(24, 9.0), np.zeros(24, bool), 1)
    assert not fw.take(other_run[0], 0.02)  # recorded in another run
    assert np.allclose(fw.omega_cmd, 2.0) and not fw.second_sender
    assert fw.take_status()[:3].all() and not fw.take_status().any()  # status bit, once


def test_a_second_sender_on_a_commanding_identifier_latches_the_modules():
    for ahead in range(0, 16):  # a forger any number of counters ahead of the service
        fw, svc = _running(3)
        forged = svc.cmd.motor_cmds(np.full(24, 30.0), np.zeros(24, bool), svc.k + ahead)
        fw.take(forged[0], 0.06)
        svc.period(fw, 0.06)  # the service's own next frames
        svc.period(fw, 0.08)
        assert fw.second_sender and fw.stopped(0.08).all(), ahead
    # the operator's release (through the service) clears it once the second sender is quiet
    fw.take(svc.cmd.estop(False, release_all=True), 0.1)
    assert fw.second_sender
    for k in range(1, 12):  # the service's heartbeat goes on; the forger is quiet
        fw.take(svc.cmd.heartbeat(3, 1), 0.08 + 0.1 * k)
    fw.take(svc.cmd.estop(False, release_all=True), 0.08 + 1.1)
    assert QUIET_S <= 1.1 and not fw.second_sender


def test_a_second_heartbeat_latches_the_modules():
    fw, svc = _running(3)
    fw.take(Commander(0x5555).announce(), 0.05)  # another run's heartbeat beside ours
    assert fw.second_sender
    fw, svc = _running(3)
    fw.take(svc.cmd.heartbeat(1, 9), 0.05)  # our nonce, the next tick, another payload...
    svc.cmd.heartbeats -= 1
    fw.take(svc.cmd.heartbeat(1, 0), 0.05)  # ...and the service's own with the same tick
    assert fw.second_sender


def test_modules_stop_while_the_heartbeat_says_estop():
    fw, svc = _running(3)
    assert not fw.stopped(0.04).any()
    svc.period(fw, 0.06, state=int(HeartbeatState.ESTOP))
    assert fw.stopped(0.06).all()
    svc.period(fw, 0.08, state=int(HeartbeatState.RUN))
    assert not fw.stopped(0.08).any()


def test_a_dead_run_is_never_followed_again():
    fw, svc = ModuleFirmware(), _Service()
    recorded = []
    for k in range(16):  # 320 ms of the service's traffic, recorded
        hb = svc.cmd.announce() if k == 0 else svc.cmd.heartbeat(1, 0)
        frames = [hb, *svc.cmd.motor_cmds(np.full(24, 5.0), np.zeros(24, bool), k)]
        recorded.append(frames)
        for f in frames:
            fw.take(f, 0.02 * k)
    t = 0.02 * 16 + HEARTBEAT_TIMEOUT_S + 0.01  # the service died
    assert fw.stopped(t).all() and fw.nonce is None
    for loop in range(5):  # the recording replayed in a loop, INIT included
        for k, frames in enumerate(recorded):
            for f in frames:
                fw.take(f, t + 0.32 * loop + 0.02 * k)
            assert fw.stopped(t + 0.32 * loop + 0.02 * k).all()


def test_modules_hold_when_valid_commands_stop():
    fw, svc = _running(5)
    t = 0.08
    fw.take(svc.cmd.heartbeat(1, 0), t + 0.02)  # heartbeats go on, commands do not
    assert not fw.stopped(t + CMD_TIMEOUT_S - 1e-6).any()
    assert fw.stopped(t + CMD_TIMEOUT_S + 1e-3).all()
    # after the timeout the counter check starts again: any counter synchronises
    fw.take(svc.cmd.heartbeat(1, 0), t + 0.12)
    frames = svc.cmd.motor_cmds(np.full(24, 1.0), np.zeros(24, bool), 12)
    assert all(fw.take(f, t + 0.2) for f in frames)


def test_modules_stop_without_a_valid_heartbeat():
    fw, svc = _running()
    forged = can.Message(
        arbitration_id=ID_HEARTBEAT, data=bytes([1, 5, 0, 0, 0x34, 0x12, 1, 0]),
        is_extended_id=False,
    )  # fmt: skip
    for k in range(1, 30):
        t = 0.02 * k
        fw.take(forged, t)  # a heartbeat without a valid CRC does not keep them alive
        for f in svc.cmd.motor_cmds(np.full(24, 1.0), np.zeros(24, bool), k):
            fw.take(f, t)
    assert fw.stopped(0.02 * 29).all() and 0.02 * 29 > HEARTBEAT_TIMEOUT_S


def test_an_estop_latches_per_source_and_each_release_is_taken_once():
    fw, svc = _running()
    fw.take(codec.encode_estop(True, 7, 0), 0.02)
    assert fw.stopped(0.02).all()
    fw.take(codec.encode_estop(False, 9), 0.04)  # another node's release
    assert fw.estop_sources == {7}
    bad = bytearray(codec.encode_estop(False, 7, 1).data)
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
    fw.take(codec.encode_estop(False, 7, 0), 0.07)  # the activation's counter: not a release
    assert fw.estop_sources == {3, 7}
    release = codec.encode_estop(False, 7, 1)
    fw.take(release, 0.08)
    assert fw.estop_sources == {3}
    fw.take(codec.encode_estop(True, 7, 2), 0.09)
    fw.take(release, 0.095)  # the recorded release, replayed: out of sequence
    assert fw.estop_sources == {3, 7}
    fw.take(codec.encode_estop(False, 9, 1, release_all=True), 0.1)  # only the service's
    assert fw.estop_sources == {3, 7}
    fw.take(codec.encode_estop(False, ONBOARD_SOURCE, 0, release_all=True), 0.1)  # no nonce
    assert fw.estop_sources == {3, 7}
    operator = svc.cmd.estop(False, release_all=True)
    fw.take(operator, 0.1)
    assert fw.estop_sources == set()
    fw.take(codec.encode_estop(True, 5, 0), 0.11)
    fw.take(operator, 0.12)  # the operator's release, replayed
    assert fw.estop_sources == {5}


@pytest.mark.parametrize("dlc", [1, 2, 3, 8])
def test_a_malformed_estop_latches_until_the_operator_releases_it(dlc):
    fw, svc = _running()
    msg = can.Message(arbitration_id=ID_ESTOP, data=bytes([1, 7, 0, 0, 0, 0, 0, 0][:dlc]),
                      is_extended_id=False)  # fmt: skip
    fw.take(msg, 0.02)
    assert fw.estop_sources == {MALFORMED}
    fw.take(codec.encode_estop(False, 7, 1), 0.04)
    assert fw.estop_sources == {MALFORMED}
    fw.take(svc.cmd.estop(False, release_all=True), 0.06)
    assert fw.estop_sources == set()


@pytest.mark.parametrize("dlc", [0, 3, 7])
def test_a_malformed_command_frame_is_rejected(dlc):
    fw, _ = _running()
    msg = can.Message(arbitration_id=ID_MOTOR_CMD + 1, data=bytes(dlc), is_extended_id=False)
    assert not fw.take(msg, 0.02)
    assert fw.rejected[3:6].all()
