"""The spool modules' command handling: the reference behaviour of the module firmware
(``docs/bus.md``, ``docs/safety.md``), used by the simulated robot (``sim.robot_bus``) and
tested on its own. Pure Python and numpy: no simulator.

* MOTOR_CMD: taken only with a valid E2E CRC and a counter that advanced by 1..3 since the last
  valid frame of that identifier (``onboard.bus.e2e.CounterCheck``); anything else is rejected
  and counted, and sets the modules' ``command_rejected`` status bit until their next STATE.
  A module holds (motor off) when no valid command arrived for ``CMD_TIMEOUT_S``; after a
  timeout the counter check starts again from the next frame.
* HEARTBEAT: only a valid one (CRC, counter) refreshes the heartbeat; without one for
  ``HEARTBEAT_TIMEOUT_S`` every motor stops.
* ESTOP: an activation is honoured from any node, whatever its CRC (a stop is never refused);
  it latches per source. A release needs a valid CRC and clears only its own source's latch;
  ``release_all`` from ``ONBOARD_SOURCE`` (the operator's release through the onboard service)
  clears every latch.
"""

from __future__ import annotations

import numpy as np

from onboard.bus import codec, e2e
from onboard.constants import (
    CMD_GROUP,
    HOLD_VELOCITY,
    ID_ESTOP,
    ID_HEARTBEAT,
    ID_MOTOR_CMD,
    N_MODULES,
    ONBOARD_SOURCE,
)

CMD_TIMEOUT_S = 0.1
HEARTBEAT_TIMEOUT_S = 0.25


class ModuleFirmware:
    """All 24 modules' command state. ``take(msg, now)`` for every received frame; ``stopped``
    and ``omega_cmd`` say what the motors do; ``now`` is the modules' time, s."""

    def __init__(self) -> None:
        self.omega_cmd = np.zeros(N_MODULES)
        self.hold = np.ones(N_MODULES, dtype=bool)
        self.last_command = np.full(N_MODULES, -np.inf)
        self.last_heartbeat = -np.inf
        self.estop_sources: set[int] = set()
        self.rejected = np.zeros(N_MODULES, dtype=bool)  # since the last status report
        self.rejected_frames = 0
        self._cmd_check = {fid: e2e.CounterCheck() for fid in codec.MOTOR_CMD_IDS}
        self._hb_check = e2e.CounterCheck()

    @property
    def estop(self) -> bool:
        return bool(self.estop_sources)

    def heartbeat_lost(self, now: float) -> bool:
        return now - self.last_heartbeat > HEARTBEAT_TIMEOUT_S

    def stopped(self, now: float) -> np.ndarray:
        """``[24]`` bool: motors that must be off now."""
        timed_out = now - self.last_command > CMD_TIMEOUT_S
        return self.hold | timed_out | self.estop | self.heartbeat_lost(now)

    def take_status(self) -> np.ndarray:
        """``[24]`` bool: modules that rejected a command since the last call (status bit 6)."""
        out = self.rejected.copy()
        self.rejected[:] = False
        return out

    def take(self, msg: object, now: float) -> bool:
        """Apply one received frame; True for an accepted MOTOR_CMD."""
        fid = int(getattr(msg, "arbitration_id", -1))
        data = bytes(getattr(msg, "data", b""))
        if getattr(msg, "is_extended_id", False) or getattr(msg, "is_remote_frame", False):
            return False
        if fid in self._cmd_check:
            return self._motor_cmd(fid, data, msg, now)
        if fid == ID_HEARTBEAT:
            if now - self.last_heartbeat > HEARTBEAT_TIMEOUT_S:
                self._hb_check.reset()
            if len(data) == 6 and self._hb_check.verdict(fid, data) is e2e.Verdict.OK:
                self.last_heartbeat = now
            else:
                self.rejected_frames += 1
            return False
        if fid == ID_ESTOP:
            self._estop(data, msg)
        return False

    def _motor_cmd(self, fid: int, data: bytes, msg: object, now: float) -> bool:
        g = fid - ID_MOTOR_CMD
        mods = slice(g * CMD_GROUP, (g + 1) * CMD_GROUP)
        check = self._cmd_check[fid]
        if np.all(now - self.last_command[mods] > CMD_TIMEOUT_S):
            check.reset()  # after a timeout: resynchronise on the next frame
        d = codec.decode(msg)
        ok = (
            isinstance(d, codec.Decoded)
            and len(data) == 8
            and check.verdict(fid, data) is e2e.Verdict.OK
        )
        if not ok:
            self.rejected[mods] = True
            self.rejected_frames += 1
            return False
        assert isinstance(d, codec.Decoded)
        for m in range(g * CMD_GROUP, (g + 1) * CMD_GROUP):
            v = d.values[f"velocity_{m:02d}"]
            self.hold[m] = v <= HOLD_VELOCITY + 1e-6
            self.omega_cmd[m] = 0.0 if self.hold[m] else v
            self.last_command[m] = now
        return True

    def _estop(self, data: bytes, msg: object) -> None:
        if len(data) >= 2 and data[0] & 1:  # a stop, from anyone, always
            self.estop_sources.add(data[1])
            return
        d = codec.decode(msg)
        if not (isinstance(d, codec.Decoded) and e2e.check(ID_ESTOP, data)):
            self.rejected_frames += 1
            return
        source = int(d.values["source"])
        if d.values["release_all"] and source == ONBOARD_SOURCE:
            self.estop_sources.clear()
        else:
            self.estop_sources.discard(source)
