"""A node that knows the protocol, against the robot (``docs/safety.md``, "Another node commands
the robot"): a forger while the service runs, replays while it is dead, and frames that only
look like commands. The simulated robot (DART) answers as the modules' firmware would; the
service runs unchanged in a thread on python-can's virtual bus (``sim.hil``)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from onboard.constants import ID_MOTOR_CMD
from tests.safety.attackers import Forger, Sniffer, cable_motion_m, frame
from tests.safety.rig import Rig, hil, telemetry_ticks

PERIOD_S = 0.02


class _Attack:
    """``run_hil``'s ``on_period``: sniffs every frame the modules receive, records the cables'
    rest lengths each period and, from ``start_s`` to ``end_s``, lets ``inject(robot)`` change
    what the modules receive after the service's frames."""

    def __init__(self, start_s: float, end_s: float) -> None:
        self.start, self.end = round(start_s / PERIOD_S), round(end_s / PERIOD_S)
        self.sniffer = Sniffer()
        self.rest: dict[int, np.ndarray] = {}
        self.wrapped = False

    def inject(self, robot: Any) -> None:  # overridden
        pass

    def __call__(self, robot: Any) -> None:
        if not self.wrapped:
            self.wrapped = True
            take, receive = robot.take, robot.receive

            def sniffing_take(msg: Any) -> bool:
                self.sniffer.see(msg)
                return take(msg)

            def attacked_receive(lockstep: bool) -> None:
                receive(lockstep)
                if self.start <= robot.period < self.end:
                    self.inject(robot)

            robot.take, robot.receive = sniffing_take, attacked_receive
        self.rest[robot.period] = robot.episode.physics.rest_m.copy()

    def moved_m(self) -> float:
        return cable_motion_m(self.rest, self.start, self.end)


def test_a_forger_with_the_protocol_moves_no_cable_while_the_service_runs(tmp_path):
    """One counter ahead of the service on every MOTOR_CMD, a forged release of every e-stop
    after each period and a forged RUN heartbeat: before the run nonce, the heartbeat's state
    and the second-sender check, all 24 cables moved at the forger's command (24 cm in 3 s)."""

    class Forging(_Attack):
        def __init__(self) -> None:
            super().__init__(2.0, 5.0)
            self.running: list[bool] = []

        def inject(self, robot: Any) -> None:
            for msg in Forger(self.sniffer).frames():
                robot.bus.send(msg)  # the service sees them
                robot.take(msg)  # and so do the modules
            self.running.append(bool((~robot.firmware.stopped(robot.time_s)).any()))

    attack = Forging()
    hil(tmp_path, attack, 5.5)
    moved = attack.moved_m()
    assert moved < 0.01, f"a cable moved {100 * moved:.1f} cm under the forger"
    assert sum(attack.running) <= 1, "a motor ran during the attack (beyond its first period)"
    ticks = telemetry_ticks(tmp_path / "telemetry")
    assert all(
        t["hold"] and any(f.startswith("foreign_command") for f in t["faults"])
        for t in ticks
        if 2.1 <= t["t"] <= 5.0
    ), "the service sees the forger and e-stops the bus"


def _recording_then_replay(tmp_path: Path, fixed: bool) -> float:
    """Record 320 ms (16 periods: the 4-bit counters wrap once) of the service's traffic at
    1.5 s; the service dies at 2.5 s (none of its frames reach the modules any more); from
    3.0 s the recording is replayed in a loop (or one period of it, the same counters, again
    and again): before the dead-run rule, that moved cables by 24 cm (19 cm fixed)."""
    rec_start, rec_end = round(1.5 / PERIOD_S), round(1.82 / PERIOD_S)
    dead, replay = round(2.5 / PERIOD_S), round(3.0 / PERIOD_S)

    class Replaying(_Attack):
        def __init__(self) -> None:
            super().__init__(3.0, 5.0)
            self.recorded: list[list[can.Message]] = []

        def __call__(self, robot: Any) -> None:
            first = not self.wrapped
            super().__call__(robot)
            if first:
                take, sniff = robot.take, self.sniffer.see

                def take_or_drop(msg: Any) -> bool:
                    k = robot.period
                    if rec_start <= k < rec_end:
                        if len(self.recorded) < k - rec_start + 1:
                            self.recorded.append([])
                        self.recorded[-1].append(frame(msg.arbitration_id, bytes(msg.data)))
                    if k >= dead:  # the service is dead: its frames never arrive
                        sniff(msg)  # (True for its commands: a lock-step robot counts them)
                        return int(msg.arbitration_id) - ID_MOTOR_CMD in range(8)
                    return take(msg)

                robot.take = take_or_drop
                self._take = take

        def inject(self, robot: Any) -> None:
            k = robot.period - replay
            if k < 0:
                return
            frames = self.recorded[0 if fixed else k % len(self.recorded)]
            for msg in frames:
                self._take(msg)

    attack = Replaying()
    hil(tmp_path, attack, 5.5)
    assert len(attack.recorded) == 16
    return attack.moved_m()


@pytest.mark.parametrize("how", ["loop", "fixed"])
def test_recorded_traffic_replayed_while_the_service_is_dead_moves_nothing(tmp_path, how):
    moved = _recording_then_replay(tmp_path, fixed=how == "fixed")
    assert moved < 0.01, f"a cable moved {100 * moved:.1f} cm under the replay"


# --- denial of service ----------------------------------------------------------------------


def _garbage(k: int) -> list[can.Message]:
    """Frames on the commanding identifiers that the modules ignore or reject."""
    return [
        can.Message(arbitration_id=ID_MOTOR_CMD, is_remote_frame=True, dlc=8, is_extended_id=False),
        frame(ID_MOTOR_CMD + 1, bytes(8)),  # fails its CRC
        frame(0x020, bytes([1, k & 0xFF, 0, 0])),  # a heartbeat of the wrong length
    ]


def test_frames_the_modules_ignore_do_not_hold_the_robot(tmp_path):
    """One such frame a second used to latch a foreign-command e-stop that only the operator
    could release: the robot was held for ever."""
    rig = Rig(tmp_path)
    try:
        rig.run(40)
        for k in range(5):
            rig.period(extra=_garbage(k))
            rig.run(49)
    finally:
        rig.stop()
    ticks = [t for t in rig.ticks() if t["t"] >= 1.0]
    assert ticks and not any(
        any(f.startswith("foreign_command") for f in t["faults"]) for t in ticks
    )
    assert sum(not t["hold"] for t in ticks) >= 0.9 * len(ticks), "the robot runs"
    assert rig.svc.io.bad_frames >= 15


def test_a_persistent_foreign_commander_holds_until_it_stops_and_the_operator_releases(
    tmp_path, caplog
):
    """A node sending commands the modules would take, one every half second; the operator's
    release lands between two of its frames (it used to free the robot until the next one)."""
    rig = Rig(tmp_path)
    sniffer = Sniffer()

    def forged() -> list[can.Message]:
        for msg in rig.raw[-40:]:  # what the service sent last, as seen on the bus
            sniffer.see(msg)
        return Forger(sniffer).motor_cmds()

    try:
        rig.run(40)
        with caplog.at_level(logging.WARNING):
            for k in range(8):  # 4 s of a foreign commander
                rig.period(extra=forged())
                if k == 5:
                    rig.run(10)
                    rig.svc.operator_release()  # between two attack frames
                    rig.run(14)
                else:
                    rig.run(24)
            rig.run(60)  # it stopped: 1.2 s quiet, still held (no release yet)
            held_after_stop = rig.ticks()[-1]["hold"]
            rig.svc.operator_release()
            rig.run(60)
    finally:
        rig.stop()
    ticks = rig.ticks()
    attack = [t for t in ticks if 0.85 <= t["t"] < 5.0]
    assert attack and all(t["hold"] for t in attack), "held while it sends, release or not"
    assert held_after_stop, "it stopped, but nobody released: still held"
    assert any(not t["hold"] for t in ticks if t["t"] >= 6.5), "quiet and released: runs"
    refusals = [r for r in caplog.records if "release refused" in r.getMessage()]
    assert len(refusals) == 1 and "foreign commander" in refusals[0].getMessage()
