"""Generate ``superball.dbc`` (``python -m onboard.bus.dbc_gen > onboard/bus/superball.dbc``).

The DBC is the one definition of the bus; both the onboard service and the simulated modules
encode and decode through it with cantools. A test checks the committed file against this
generator. Layout and rates: ``docs/bus.md``.
"""

from __future__ import annotations

import sys

N_MODULES = 24
CMD_GROUP = 3  # modules per motor command frame (three int16, then E2E counter and CRC)

ID_ESTOP = 0x010
ID_HEARTBEAT = 0x020
ID_MOTOR_CMD = 0x080  # + group 0..5
ID_STATE = 0x100  # + module
ID_ACCEL = 0x140  # + module
ID_GYRO = 0x180  # + module

RATE_HZ = {"STATE": 50, "ACCEL": 25, "GYRO": 25, "MOTOR_CMD": 50, "HEARTBEAT": 10, "ESTOP": 10}

STATUS_BITS = {
    0: "motor_enabled",
    1: "fault_overcurrent",
    2: "fault_encoder",
    3: "fault_imu",
    4: "estop_latched",
    5: "heartbeat_lost",
    6: "command_rejected",
}
ONBOARD_SOURCE = 1  # the onboard service's ESTOP source id; other nodes use other ids


def _sg(
    name: str,
    start: int,
    length: int,
    signed: bool,
    scale: float,
    lo: float,
    hi: float,
    unit: str,
    rx: str,
) -> str:
    sign = "-" if signed else "+"
    return f' SG_ {name} : {start}|{length}@1{sign} ({scale:g},0) [{lo:g}|{hi:g}] "{unit}" {rx}'


def generate() -> str:
    mods = [f"MODULE_{m:02d}" for m in range(N_MODULES)]
    out = [
        'VERSION "superball-bus-2"',
        "",
        "NS_ :",
        "",
        "BS_:",
        "",
        "BU_: ONBOARD " + " ".join(mods),
        "",
    ]
    cycle: dict[int, int] = {}
    comments: list[str] = []
    e2e = ",".join(mods)
    out += [
        f"BO_ {ID_ESTOP} ESTOP: 4 ONBOARD",
        _sg("active", 0, 1, False, 1, 0, 1, "", e2e),
        _sg("release_all", 1, 1, False, 1, 0, 1, "", e2e),
        _sg("source", 8, 8, False, 1, 0, 255, "", e2e),
        _sg("counter", 16, 4, False, 1, 0, 15, "", e2e),
        _sg("crc", 24, 8, False, 1, 0, 255, "", e2e),
        "",
    ]
    cycle[ID_ESTOP] = 1000 // RATE_HZ["ESTOP"]
    comments.append(
        f'CM_ BO_ {ID_ESTOP} "Emergency stop: sent on change and repeated at 10 Hz while active. '
        "Modules latch motors off per source; a release (active 0) with a valid CRC clears only "
        f"its own source; release_all from source {ONBOARD_SOURCE} (the onboard service, on the "
        "operator's command) clears every source. E2E: counter, CRC-8 SAE J1850.\";"
    )
    out += [
        f"BO_ {ID_HEARTBEAT} HEARTBEAT: 6 ONBOARD",
        _sg("state", 0, 8, False, 1, 0, 255, "", e2e),
        _sg("tick", 8, 16, False, 1, 0, 65535, "", e2e),
        _sg("faults", 24, 8, False, 1, 0, 255, "", e2e),
        _sg("counter", 32, 4, False, 1, 0, 15, "", e2e),
        _sg("crc", 40, 8, False, 1, 0, 255, "", e2e),
        "",
    ]
    cycle[ID_HEARTBEAT] = 1000 // RATE_HZ["HEARTBEAT"]
    comments.append(
        f'CM_ BO_ {ID_HEARTBEAT} "Onboard heartbeat, 10 Hz; state 0 init, 1 run, 2 hold, 3 estop. '
        'Modules stop their motors when no valid one (CRC, counter advanced) arrived for 250 ms.";'
    )
    for g in range(N_MODULES // CMD_GROUP):
        fid = ID_MOTOR_CMD + g
        out.append(f"BO_ {fid} MOTOR_CMD_{g}: 8 ONBOARD")
        rx = ",".join(mods[g * CMD_GROUP : (g + 1) * CMD_GROUP])
        for k in range(CMD_GROUP):
            m = g * CMD_GROUP + k
            out.append(
                _sg(f"velocity_{m:02d}", 16 * k, 16, True, 0.01, -327.68, 327.67, "rad/s", mods[m])
            )
        out.append(_sg("counter", 48, 4, False, 1, 0, 15, "", rx))
        out.append(_sg("crc", 56, 8, False, 1, 0, 255, "", rx))
        out.append("")
        cycle[fid] = 1000 // RATE_HZ["MOTOR_CMD"]
        first, last = CMD_GROUP * g, CMD_GROUP * g + CMD_GROUP - 1
        comments.append(
            f'CM_ BO_ {fid} "Spool velocity commands for modules {first}..{last}; 0x8000 in a '
            "slot means hold (motor off). E2E: counter, CRC-8 SAE J1850 over the id and bytes "
            '0-6; modules hold when no valid one arrived for 100 ms.";'
        )
    for m in range(N_MODULES):
        out += [
            f"BO_ {ID_STATE + m} STATE_{m:02d}: 8 {mods[m]}",
            _sg("encoder_angle", 0, 32, True, 0.0001, -214748.3648, 214748.3647, "rad", "ONBOARD"),
            _sg("motor_velocity", 32, 16, True, 0.01, -327.68, 327.67, "rad/s", "ONBOARD"),
            _sg("status", 48, 8, False, 1, 0, 255, "", "ONBOARD"),
            _sg("counter", 56, 8, False, 1, 0, 255, "", "ONBOARD"),
            "",
        ]
        cycle[ID_STATE + m] = 1000 // RATE_HZ["STATE"]
        for base, name, prefix, scale, unit in (
            (ID_ACCEL, "ACCEL", "a", 0.002, "m/s^2"),
            (ID_GYRO, "GYRO", "g", 0.001, "rad/s"),
        ):
            lo, hi = -32768 * scale, 32767 * scale
            out += [f"BO_ {base + m} {name}_{m:02d}: 7 {mods[m]}"]
            out += [
                _sg(f"{prefix}{ax}", 16 * i, 16, True, scale, lo, hi, unit, "ONBOARD")
                for i, ax in enumerate("xyz")
            ]
            out += [_sg("counter", 48, 8, False, 1, 0, 255, "", "ONBOARD"), ""]
            cycle[base + m] = 1000 // RATE_HZ[name]
    bits = ", ".join(f"bit {b} {n}" for b, n in STATUS_BITS.items())
    comments.append(f'CM_ SG_ {ID_STATE} status "{bits}";')
    out += comments
    out += ["", 'BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;', 'BA_DEF_DEF_ "GenMsgCycleTime" 0;']
    out += [f'BA_ "GenMsgCycleTime" BO_ {fid} {ms};' for fid, ms in cycle.items()]
    return "\n".join(out) + "\n"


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
