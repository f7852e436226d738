"""Generate ``superball.dbc`` (``python -m onboard.bus.dbc_gen > onboard/bus/superball.dbc``).

The DBC is the one definition of the bus's layout; both the onboard service and the simulated
modules encode and decode through it with cantools. It is built with cantools' own database
objects and written by cantools' DBC writer, from the facts in ``onboard.constants``: value
tables name the hold sentinel and the heartbeat states, each status bit is its own signal, and
cycle times are ``GenMsgCycleTime`` attributes, so third-party tools (``cantools decode``,
SavvyCAN, ...) show what a frame means. A test checks the committed file against this generator.
Layout and rates: ``docs/bus.md``.
"""

from __future__ import annotations

import sys
from collections import OrderedDict
from typing import Any

from onboard.constants import (
    CMD_GROUP,
    HOLD_RAW,
    ID_ACCEL,
    ID_ESTOP,
    ID_GYRO,
    ID_HEARTBEAT,
    ID_MOTOR_CMD,
    ID_STATE,
    N_MODULES,
    N_MOTOR_FRAMES,
    ONBOARD_SOURCE,
    RATE_HZ,
    VELOCITY_SCALE,
    HeartbeatState,
    Status,
)

DBC_VERSION = "superball-bus-4"
MODULES = [f"MODULE_{m:02d}" for m in range(N_MODULES)]
STATUS_SIGNALS = {flag.name.lower(): flag for flag in Status}  # type: ignore[union-attr]


def _signal(
    name: str,
    start: int,
    length: int,
    receivers: list[str],
    *,
    signed: bool = False,
    scale: float = 1,
    unit: str = "",
    choices: dict[int, str] | None = None,
    comment: str | None = None,
) -> Any:
    from cantools.database.can import Signal
    from cantools.database.conversion import BaseConversion

    raw_lo, raw_hi = (
        (-(1 << (length - 1)), (1 << (length - 1)) - 1) if signed else (0, (1 << length) - 1)
    )
    return Signal(
        name,
        start,
        length,
        is_signed=signed,
        conversion=BaseConversion.factory(
            scale=scale, offset=0, choices=OrderedDict(choices) if choices else None
        ),
        minimum=round(raw_lo * scale, 10),
        maximum=round(raw_hi * scale, 10),
        unit=unit or None,
        receivers=receivers,
        comment=comment,
    )


def _e2e(start: int, receivers: list[str]) -> list[Any]:
    return [_signal("counter", start, 4, receivers), _signal("crc", start + 8, 8, receivers)]


def _message(
    fid: int,
    name: str,
    length: int,
    signals: list[Any],
    sender: str,
    rate: str,
    comment: str | None = None,
) -> Any:
    from cantools.database.can import Message

    return Message(
        fid,
        name,
        length,
        signals,
        senders=[sender],
        cycle_time=1000 // RATE_HZ[rate],
        comment=comment,
    )


def database() -> Any:
    """The bus as a ``cantools.database.can.Database``."""
    from cantools.database.can import Database, Node

    msgs = [
        _message(
            ID_ESTOP, "ESTOP", 4,
            [_signal("active", 0, 1, MODULES), _signal("release_all", 1, 1, MODULES),
             _signal("source", 8, 8, MODULES, choices={ONBOARD_SOURCE: "ONBOARD"}),
             *_e2e(16, MODULES)],
            "ONBOARD", "ESTOP",
            "Emergency stop: sent on change and repeated at 10 Hz while active. Modules latch "
            "motors off per source, whatever the CRC; a release (active 0) with a valid CRC and "
            "an advanced counter clears only its own source; release_all from source "
            f"{ONBOARD_SOURCE} (the onboard service, on the operator's command) clears every "
            "source. E2E: counter, CRC-8 SAE J1850 (source 1: under the run nonce).",
        ),
        _message(
            ID_HEARTBEAT, "HEARTBEAT", 8,
            [_signal("state", 0, 8, MODULES, choices={s.value: s.name for s in HeartbeatState}),
             _signal("tick", 8, 16, MODULES, comment="sequence number in the run, +1 each"),
             _signal("faults", 24, 8, MODULES, comment="how many faults the service has now"),
             _signal("nonce", 32, 16, MODULES, comment="the run nonce, in every command's CRC"),
             *_e2e(48, MODULES)],
            "ONBOARD", "HEARTBEAT",
            "Onboard heartbeat, 10 Hz. Modules follow a run from an INIT heartbeat whose nonce "
            "they never saw lost; they stop their motors while it says ESTOP or INIT and when no "
            "valid one (CRC, tick advanced, their run's nonce) arrived for 250 ms.",
        ),
    ]  # fmt: skip
    for g in range(N_MOTOR_FRAMES):
        rx = MODULES[g * CMD_GROUP : (g + 1) * CMD_GROUP]
        slots = [
            _signal(
                f"velocity_{m:02d}", 16 * k, 16, [MODULES[m]], signed=True, scale=VELOCITY_SCALE,
                unit="rad/s", choices={HOLD_RAW: "HOLD"},
            )
            for k, m in enumerate(range(g * CMD_GROUP, (g + 1) * CMD_GROUP))
        ]  # fmt: skip
        msgs.append(
            _message(
                ID_MOTOR_CMD + g, f"MOTOR_CMD_{g}", 8, [*slots, *_e2e(48, rx)], "ONBOARD", "MOTOR_CMD",
                f"Spool velocity commands for modules {g * CMD_GROUP}..{(g + 1) * CMD_GROUP - 1}; "
                "HOLD (raw 0x8000) in a slot: motor off, brake on. E2E: counter, CRC-8 SAE J1850 "
                "over the id and bytes 0-6; modules hold when no valid one arrived for 100 ms.",
            )
        )  # fmt: skip
    for m, mod in enumerate(MODULES):
        bits = [
            _signal(name, 48 + flag.bit_length() - 1, 1, ["ONBOARD"])
            for name, flag in STATUS_SIGNALS.items()
        ]
        msgs.append(
            _message(
                ID_STATE + m, f"STATE_{m:02d}", 8,
                [_signal("encoder_angle", 0, 32, ["ONBOARD"], signed=True, scale=1e-4, unit="rad"),
                 _signal("motor_velocity", 32, 16, ["ONBOARD"], signed=True, scale=VELOCITY_SCALE,
                         unit="rad/s"),
                 *bits, _signal("counter", 56, 8, ["ONBOARD"])],
                mod, "STATE",
            )
        )  # fmt: skip
        for base, name, prefix, scale, unit in (
            (ID_ACCEL, "ACCEL", "a", 0.002, "m/s^2"),
            (ID_GYRO, "GYRO", "g", 0.001, "rad/s"),
        ):
            axes = [
                _signal(
                    f"{prefix}{ax}", 16 * i, 16, ["ONBOARD"], signed=True, scale=scale, unit=unit
                )
                for i, ax in enumerate("xyz")
            ]
            msgs.append(
                _message(
                    base + m,
                    f"{name}_{m:02d}",
                    7,
                    [*axes, _signal("counter", 48, 8, ["ONBOARD"])],
                    mod,
                    name,
                )
            )
    return Database(msgs, [Node("ONBOARD"), *(Node(n) for n in MODULES)], version=DBC_VERSION)


def generate() -> str:
    """The DBC text, as cantools writes it."""
    text: str = database().as_dbc_string()
    return text


def main(argv: list[str] | None = None) -> int:
    """``python -m onboard.bus.dbc_gen > onboard/bus/superball.dbc``: write the DBC."""
    from onboard import cli

    cli.ArgumentParser(prog="python -m onboard.bus.dbc_gen", description=main.__doc__).parse_args(
        argv
    )
    sys.stdout.write(generate())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
