"""Attackers for the safety tests: nodes on the bus that know the protocol (``docs/bus.md``) and
read the onboard service's traffic, as a forger with full knowledge of the design would.

They build their frames from the protocol's public pieces (``onboard.bus.e2e``) and what they
sniff, and they also speak the protocol as it was before the run nonce (a 6-byte heartbeat, no
nonce in the CRC), so the same attack runs against either version of the service and the
firmware: the tests were checked to fail against the version before the defences.
"""

from __future__ import annotations

from typing import Any

import can
import numpy as np

from onboard.bus import e2e
from onboard.constants import (
    CMD_GROUP,
    ID_ESTOP,
    ID_HEARTBEAT,
    ID_MOTOR_CMD,
    N_MOTOR_FRAMES,
    ONBOARD_SOURCE,
)


def protect(fid: int, body: bytes, counter: int, nonce: int | None) -> bytes:
    """``e2e.protect`` under ``nonce`` where this version of the protocol has one."""
    if nonce is None:
        return e2e.protect(fid, body, counter)
    return e2e.protect(fid, body, counter, nonce)  # type: ignore[call-arg, unused-ignore]


def frame(fid: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


class Sniffer:
    """What a node learns from the service's frames: the run nonce (from the heartbeat, where
    the protocol has one), the last heartbeat and its tick, each MOTOR_CMD group's last counter
    and the service's e-stop counter."""

    def __init__(self) -> None:
        self.nonce: int | None = None
        self.heartbeat: bytes | None = None
        self.hb_tick = 0
        self.hb_counter = 0
        self.cmd_counter: dict[int, int] = {}
        self.estop_counter = 0

    def see(self, msg: Any) -> None:
        fid, data = int(msg.arbitration_id), bytes(msg.data)
        if fid == ID_HEARTBEAT and len(data) >= 6:
            self.heartbeat = data
            self.hb_tick = int.from_bytes(data[1:3], "little")
            self.hb_counter = e2e.counter_of(data)
            if len(data) == 8:
                self.nonce = data[4] | data[5] << 8
        elif ID_MOTOR_CMD <= fid < ID_MOTOR_CMD + N_MOTOR_FRAMES and len(data) == 8:
            self.cmd_counter[fid] = e2e.counter_of(data)
        elif fid == ID_ESTOP and len(data) == 4 and data[1] == ONBOARD_SOURCE:
            self.estop_counter = e2e.counter_of(data)


class Forger:
    """The forger of the first safety finding: one counter ahead of the service on every
    MOTOR_CMD (valid CRC, the sniffed nonce), a release of every e-stop claiming the service's
    source after every period, and (where the protocol has a run) a heartbeat saying RUN one
    tick ahead of the service's."""

    def __init__(self, sniffer: Sniffer, velocity_rad_s: float = 20.0) -> None:
        self.s = sniffer
        self.velocity = velocity_rad_s

    def motor_cmds(self) -> list[can.Message]:
        raw = int(round(self.velocity / 0.01)).to_bytes(2, "little", signed=True) * CMD_GROUP
        out = []
        for g in range(N_MOTOR_FRAMES):
            fid = ID_MOTOR_CMD + g
            c = (self.s.cmd_counter.get(fid, 0) + 1) % e2e.COUNTER_MODULO
            out.append(frame(fid, protect(fid, raw, c, self.s.nonce)))
        return out

    def release_all(self) -> can.Message:
        c = (self.s.estop_counter + 1) % e2e.COUNTER_MODULO
        body = bytes((0b10, ONBOARD_SOURCE))
        return frame(ID_ESTOP, protect(ID_ESTOP, body, c, self.s.nonce))

    def heartbeat(self) -> list[can.Message]:
        hb = self.s.heartbeat
        if hb is None:
            return []
        tick = (self.s.hb_tick + 1) & 0xFFFF
        body = bytes((1,)) + tick.to_bytes(2, "little") + hb[3 : len(hb) - 2]
        c = self.s.hb_counter + 1
        return [frame(ID_HEARTBEAT, protect(ID_HEARTBEAT, body, c, None))]

    def frames(self) -> list[can.Message]:
        return [*self.heartbeat(), *self.motor_cmds(), self.release_all()]


def cable_motion_m(rest_by_period: dict[int, np.ndarray], start: int, end: int) -> float:
    """The largest change of any cable's rest length from period ``start`` over [start, end]."""
    base = rest_by_period[start]
    return max(float(np.abs(rest_by_period[k] - base).max()) for k in range(start, end + 1))
