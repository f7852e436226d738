"""The spool modules' command handling: the reference behaviour of the module firmware
(``docs/bus.md``, ``docs/safety.md``), used by the simulated robot (``sim.hardware.robot_bus``) and
tested on its own. Pure Python and numpy: no simulator.

* HEARTBEAT: the modules follow one run at a time. They start following a run from an INIT
  heartbeat whose nonce they have never seen lost (a run whose heartbeat timed out is dead: its
  nonce is never followed again, so recorded traffic of an ended run moves nothing). While they
  follow a run, a heartbeat counts only with a valid CRC, that run's nonce and a sequence number
  ("tick") advanced by 1..3; a heartbeat with another nonce, a tick that went back or the same
  tick with another payload is proof of a second commander and latches the modules off
  (``second_sender``). Without a valid heartbeat for ``HEARTBEAT_TIMEOUT_S`` every motor stops
  and the run is dead; while the heartbeat says ESTOP or INIT every motor stops.
* MOTOR_CMD: taken only while a run is followed, with a valid CRC under its nonce and a counter
  that advanced by 1..3 since the last valid frame of that identifier (``e2e.CounterCheck``); a
  conflicting counter (the same one with another payload, or one that went back) is proof of a
  second sender and latches the modules off; anything else is rejected and counted, and sets
  the modules' ``command_rejected`` status bit until their next STATE. A module holds (motor off)
  when no valid command arrived for ``CMD_TIMEOUT_S``; after a timeout the counter check starts
  again from the next frame.
* ESTOP: ``onboard.bus.estop.EstopLatches``, the rule the service applies too: an activation is
  honoured from any node, whatever its CRC or length; a release needs a valid CRC and an advanced
  counter, and is taken once; ``release_all`` from ``ONBOARD_SOURCE`` (the operator's release
  through the onboard service) clears every latch, and the second-sender latch once no
  conflict was seen for ``QUIET_S`` (a forger that goes on cannot release itself).
"""

from __future__ import annotations

import numpy as np

from onboard.bus import codec, e2e
from onboard.bus.estop import EstopEvent, EstopLatches
from onboard.constants import (
    CMD_GROUP,
    HOLD_VELOCITY,
    ID_ESTOP,
    ID_HEARTBEAT,
    ID_MOTOR_CMD,
    N_MODULES,
    HeartbeatState,
)

CMD_TIMEOUT_S = 0.1
HEARTBEAT_TIMEOUT_S = 0.25
QUIET_S = 1.0  # the second-sender latch is released only after this long without a conflict
HEARTBEAT_LENGTH = 8
TICK_MODULO = 1 << 16
_STOPPING_STATES = (int(HeartbeatState.ESTOP), int(HeartbeatState.INIT))


class ModuleFirmware:
    """All 24 modules' command state. ``take(msg, now)`` for every received frame; ``stopped``
    and ``omega_cmd`` say what the motors do; ``now`` is the modules' time, s."""

    def __init__(self) -> None:
        self.omega_cmd = np.zeros(N_MODULES)
        self.hold = np.ones(N_MODULES, dtype=bool)
        self.last_command = np.full(N_MODULES, -np.inf)
        self.last_heartbeat = -np.inf
        self.latches = EstopLatches()
        self.second_sender = False  # latched on proof of a second commander; operator release
        self.nonce: int | None = None  # the run followed
        self.dead_nonces: set[int] = set()  # runs whose heartbeat was lost: never followed again
        self.heartbeat_state = int(HeartbeatState.INIT)
        self._tick: int | None = None
        self._hb_data = b""
        self.rejected = np.zeros(N_MODULES, dtype=bool)  # since the last status report
        self.rejected_frames = 0
        self.conflicts = 0
        self.last_conflict = -np.inf
        self._cmd_check = {fid: e2e.CounterCheck() for fid in codec.MOTOR_CMD_IDS}

    @property
    def estop_sources(self) -> set[int]:
        return self.latches.sources

    @property
    def estop(self) -> bool:
        return bool(self.latches) or self.second_sender

    def heartbeat_lost(self, now: float) -> bool:
        return now - self.last_heartbeat > HEARTBEAT_TIMEOUT_S

    def _expire(self, now: float) -> None:
        """A followed run whose heartbeat timed out is dead."""
        if self.nonce is not None and self.heartbeat_lost(now):
            self.dead_nonces.add(self.nonce)
            self.nonce = None
            self._tick = None

    def stopped(self, now: float) -> np.ndarray:
        """``[24]`` bool: motors that must be off now."""
        self._expire(now)
        timed_out = now - self.last_command > CMD_TIMEOUT_S
        halted = self.estop or self.nonce is None or self.heartbeat_state in _STOPPING_STATES
        return self.hold | timed_out | halted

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
        self._expire(now)
        if fid in self._cmd_check:
            return self._motor_cmd(fid, data, msg, now)
        if fid == ID_HEARTBEAT:
            self._heartbeat(data, now)
        elif fid == ID_ESTOP:
            event = self.latches.take(data, self.nonce)
            if event is EstopEvent.RELEASED_ALL and now - self.last_conflict >= QUIET_S:
                self.second_sender = False  # the operator's release, once the forger is quiet
            elif event is EstopEvent.REJECTED:
                self.rejected_frames += 1
        return False

    def _conflict(self, now: float) -> None:
        self.second_sender = True
        self.conflicts += 1
        self.last_conflict = now

    def _heartbeat(self, data: bytes, now: float) -> None:
        if len(data) != HEARTBEAT_LENGTH or not e2e.check(ID_HEARTBEAT, data):
            self.rejected_frames += 1
            return
        state, tick, nonce = data[0], int.from_bytes(data[1:3], "little"), data[4] | data[5] << 8
        if self.nonce is None:  # follow a new run only from its INIT, and never a dead one
            if state != int(HeartbeatState.INIT) or nonce in self.dead_nonces:
                self.rejected_frames += 1
                return
            self.nonce = nonce
            self.latches.new_run()
            for check in self._cmd_check.values():
                check.reset()
        elif nonce != self.nonce:  # another commander's heartbeat beside the followed one
            self._conflict(now)
            return
        elif self._tick is not None:
            delta = (tick - self._tick) % TICK_MODULO
            if delta == 0 and data != self._hb_data or delta > TICK_MODULO // 2:
                self._conflict(now)  # the same tick with another payload, or the tick went back
                return
            if not 1 <= delta <= e2e.MAX_DELTA:
                self.rejected_frames += 1  # a repeat (replay) or a jump
                return
        self._tick, self._hb_data = tick, data
        self.heartbeat_state = state
        self.last_heartbeat = now

    def _motor_cmd(self, fid: int, data: bytes, msg: object, now: float) -> bool:
        g = fid - ID_MOTOR_CMD
        mods = slice(g * CMD_GROUP, (g + 1) * CMD_GROUP)
        check = self._cmd_check[fid]
        if np.all(now - self.last_command[mods] > CMD_TIMEOUT_S):
            check.reset()  # after a timeout: resynchronise on the next frame
        d = codec.decode(msg)
        verdict = (
            check.verdict(fid, data, self.nonce)
            if isinstance(d, codec.Decoded) and len(data) == 8 and self.nonce is not None
            else e2e.Verdict.BAD_CRC
        )
        if verdict is e2e.Verdict.CONFLICT:
            self._conflict(now)
        if verdict is not e2e.Verdict.OK:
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
