"""The commanding side of the bus protocol for one run (``docs/bus.md``): the run nonce, the
heartbeat's sequence number and the e-stop counter. The onboard service and the calibration
wizard each hold one; every frame they send that commands the robot comes from here.

A run starts with INIT heartbeats: the modules follow a run (take its nonce) only from an INIT
heartbeat whose nonce they have not seen lost, so a run's first heartbeats must be INIT
(``announce``); the sender goes on sending INIT while any module reports that it lost the
heartbeat, so a module that restarted joins the run again.
"""

from __future__ import annotations

import secrets
from typing import Any

import numpy as np

from onboard.bus import codec, e2e
from onboard.constants import ID_ESTOP, ONBOARD_SOURCE, HeartbeatState

# the identifiers whose CRC folds the nonce in
NONCE_IDS = (*codec.MOTOR_CMD_IDS, ID_ESTOP)


def new_nonce() -> int:
    """A fresh run nonce, 1..65535, one that changes the CRC of every identifier it protects
    (``e2e.nonce_changes_crc``: else a sender without the nonce would pass on that one)."""
    while True:
        nonce = 1 + secrets.randbelow(0xFFFF)
        if all(e2e.nonce_changes_crc(fid, nonce) for fid in NONCE_IDS):
            return nonce


class Commander:
    def __init__(self, nonce: int | None = None) -> None:
        self.nonce = new_nonce() if nonce is None else nonce & 0xFFFF
        self.heartbeats = 0  # the heartbeat's sequence number ("tick"): +1 per heartbeat
        self.estops = 0

    def heartbeat(self, state: int, faults: int) -> Any:
        msg = codec.encode_heartbeat(state, self.heartbeats, faults, nonce=self.nonce)
        self.heartbeats += 1
        return msg

    def announce(self) -> Any:
        """An INIT heartbeat: the modules may follow this run from it."""
        return self.heartbeat(int(HeartbeatState.INIT), 0)

    def motor_cmds(self, velocity_rad_s: np.ndarray, hold: np.ndarray, counter: int) -> list[Any]:
        return codec.encode_motor_cmds(velocity_rad_s, hold, counter, nonce=self.nonce)

    def estop(self, active: bool, release_all: bool = False) -> Any:
        msg = codec.encode_estop(
            active, ONBOARD_SOURCE, self.estops, release_all=release_all, nonce=self.nonce
        )
        self.estops += 1
        return msg
