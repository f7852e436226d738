"""Encode and decode the bus's frames through the DBC (cantools), for both sides of the bus.

``decode`` never raises: a frame that is not ours or not well-formed comes back as a
``BadFrame`` with the reason, so the 10 Hz path can count it, log it (rate-limited) and go on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import numpy as np

from onboard.bus import e2e
from onboard.bus.dbc_gen import STATUS_SIGNALS
from onboard.constants import (
    CMD_GROUP,
    HOLD_VELOCITY,
    ID_ACCEL,
    ID_ESTOP,
    ID_GYRO,
    ID_HEARTBEAT,
    ID_MOTOR_CMD,
    ID_STATE,
    N_MODULES,
    N_MOTOR_FRAMES,
    ONBOARD_SOURCE,
)


@dataclass(frozen=True)
class Decoded:
    """A well-formed frame: ``kind`` in {state, accel, gyro, motor_cmd, heartbeat, estop}."""

    kind: str
    module: int  # module id, or command group for motor_cmd, -1 for bus-wide messages
    values: dict[str, float]
    timestamp: float


@dataclass(frozen=True)
class BadFrame:
    reason: str
    arbitration_id: int


@cache
def database() -> Any:
    import cantools

    text = resources.files("onboard.bus").joinpath("superball.dbc").read_text()
    return cantools.database.load_string(text, database_format="dbc")


@cache
def _by_id() -> dict[int, tuple[str, int, Any]]:
    table: dict[int, tuple[str, int, Any]] = {}
    db = database()
    for msg in db.messages:
        fid = msg.frame_id
        if fid == ID_ESTOP:
            table[fid] = ("estop", -1, msg)
        elif fid == ID_HEARTBEAT:
            table[fid] = ("heartbeat", -1, msg)
        elif ID_MOTOR_CMD <= fid < ID_MOTOR_CMD + N_MOTOR_FRAMES:
            table[fid] = ("motor_cmd", fid - ID_MOTOR_CMD, msg)
        elif ID_STATE <= fid < ID_STATE + N_MODULES:
            table[fid] = ("state", fid - ID_STATE, msg)
        elif ID_ACCEL <= fid < ID_ACCEL + N_MODULES:
            table[fid] = ("accel", fid - ID_ACCEL, msg)
        elif ID_GYRO <= fid < ID_GYRO + N_MODULES:
            table[fid] = ("gyro", fid - ID_GYRO, msg)
    return table


def _frame(fid: int, data: bytes) -> Any:
    import can

    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def decode(msg: Any) -> Decoded | BadFrame:
    """A received ``can.Message`` -> ``Decoded`` or ``BadFrame`` (never raises)."""
    try:
        fid = int(msg.arbitration_id)
        if getattr(msg, "is_error_frame", False):
            return BadFrame("error frame", fid)
        if getattr(msg, "is_remote_frame", False):
            return BadFrame("remote frame", fid)
        if getattr(msg, "is_extended_id", False):
            return BadFrame("extended identifier", fid)
        entry = _by_id().get(fid)
        if entry is None:
            return BadFrame("unknown identifier", fid)
        kind, module, dbmsg = entry
        data = bytes(msg.data)
        if len(data) != dbmsg.length:
            return BadFrame(f"length {len(data)}, expected {dbmsg.length}", fid)
        values = {
            k: float(v) for k, v in dbmsg.decode(data, decode_choices=False, scaling=True).items()
        }
        if kind == "state":  # the status bits, one signal each in the DBC, as one status byte
            values["status"] = float(
                sum(int(flag) for name, flag in STATUS_SIGNALS.items() if values.pop(name))
            )
        return Decoded(kind, module, values, float(msg.timestamp or 0.0))
    except Exception as err:  # anything a hostile frame can provoke
        return BadFrame(f"undecodable: {err}", int(getattr(msg, "arbitration_id", -1) or -1))


def _clip(x: float, lo: float, hi: float) -> float:
    x = float(x)
    return min(max(x, lo), hi) if math.isfinite(x) else 0.0


# --- onboard side ----------------------------------------------------------------------------


MOTOR_CMD_IDS = range(ID_MOTOR_CMD, ID_MOTOR_CMD + N_MOTOR_FRAMES)
# identifiers only the onboard service transmits: one it did not send is a foreign command
COMMAND_IDS = frozenset((ID_HEARTBEAT, *MOTOR_CMD_IDS))


@cache
def _motor_cmd_scale() -> float | None:
    """The MOTOR_CMD slots' scale when the DBC lays them out as ``CMD_GROUP`` little-endian int16
    at bits 0, 16, 32 with offset 0, then the E2E counter (bits 48-51) and CRC (56-63) (it does;
    checked here, so the DBC stays the one definition); None means "encode through cantools"."""
    scales = set()
    for g in range(N_MOTOR_FRAMES):
        msg = _by_id()[ID_MOTOR_CMD + g][2]
        if msg.length != 8 or len(msg.signals) != CMD_GROUP + 2:
            return None
        tail = (msg.get_signal_by_name("counter"), msg.get_signal_by_name("crc"))
        if [(t.start, t.length) for t in tail] != [(48, 4), (56, 8)]:
            return None
        for k in range(CMD_GROUP):
            sig = msg.get_signal_by_name(f"velocity_{g * CMD_GROUP + k:02d}")
            ok = (sig.start, sig.length, sig.byte_order, sig.is_signed, sig.offset) == (
                16 * k,
                16,
                "little_endian",
                True,
                0,
            )
            if not ok:
                return None
            scales.add(float(sig.scale))
    return scales.pop() if len(scales) == 1 else None


def encode_motor_cmds(
    velocity_rad_s: np.ndarray, hold: np.ndarray, counter: int, nonce: int | None = None
) -> list[Any]:
    """24 spool velocity commands (``hold`` True: motor off) -> 8 MOTOR_CMD frames, each with the
    E2E ``counter`` (mod 16; the sender must advance it by one per period: modules reject a
    repeated counter) and CRC (``e2e``) under the run ``nonce`` (the modules take commands only
    under the nonce of the heartbeat they follow; ``onboard.bus.commander``).

    Non-finite velocities are sent as 0 and others are clipped to the slot's range. The frames
    are packed with numpy (three int16 per frame, layout checked against the DBC by
    ``_motor_cmd_scale``): this runs on every 50 Hz tick and cantools' ``encode`` took about
    50 us of it (hot; about 4x that within the tick). ``encode_motor_cmds_cantools`` is the
    reference it is tested against.
    """
    scale = _motor_cmd_scale()
    if scale is None:
        return encode_motor_cmds_cantools(velocity_rad_s, hold, counter, nonce)
    v = np.asarray(velocity_rad_s, dtype=np.float64)
    v = np.where(np.isfinite(v), v, 0.0)
    raw = np.rint(np.clip(v, -327.67, 327.67) / scale)
    raw = np.where(np.asarray(hold, dtype=bool), round(HOLD_VELOCITY / scale), raw)
    data = raw.astype("<i2").tobytes()
    n = 2 * CMD_GROUP
    return [
        _frame(
            ID_MOTOR_CMD + g,
            e2e.protect(ID_MOTOR_CMD + g, data[n * g : n * g + n], counter, nonce),
        )
        for g in range(N_MOTOR_FRAMES)
    ]


def encode_motor_cmds_cantools(
    velocity_rad_s: np.ndarray, hold: np.ndarray, counter: int, nonce: int | None = None
) -> list[Any]:
    """``encode_motor_cmds`` through cantools' encoder (the reference; slower)."""
    frames = []
    table = _by_id()
    for g in range(N_MOTOR_FRAMES):
        fid = ID_MOTOR_CMD + g
        vals: dict[str, float] = {"counter": counter % e2e.COUNTER_MODULO, "crc": 0}
        for k in range(CMD_GROUP):
            m = g * CMD_GROUP + k
            v = HOLD_VELOCITY if hold[m] else _clip(float(velocity_rad_s[m]), -327.67, 327.67)
            vals[f"velocity_{m:02d}"] = v
        frames.append(_frame(fid, _with_crc(fid, table[fid][2].encode(vals, strict=False), nonce)))
    return frames


def _with_crc(fid: int, data: bytes, nonce: int | None = None) -> bytes:
    """``data`` (encoded with crc 0) with its E2E CRC byte filled in."""
    return e2e.protect(fid, data[:-2], e2e.counter_of(data), nonce)


def encode_heartbeat(
    state: int, tick: int, faults: int, counter: int | None = None, nonce: int = 0
) -> Any:
    """The onboard heartbeat: ``tick`` is the heartbeat's sequence number in its run (+1 per
    heartbeat; the modules take a heartbeat only when it advanced), ``nonce`` the run's nonce
    (sent in the frame; ``onboard.bus.commander``); the E2E counter defaults to ``tick`` mod 16."""
    msg = _by_id()[ID_HEARTBEAT][2]
    c = tick if counter is None else counter
    values = {
        "state": state & 0xFF,
        "tick": tick & 0xFFFF,
        "faults": min(max(faults, 0), 255),
        "nonce": nonce & 0xFFFF,
        "counter": c % e2e.COUNTER_MODULO,
        "crc": 0,
    }
    return _frame(ID_HEARTBEAT, _with_crc(ID_HEARTBEAT, msg.encode(values)))


def encode_estop(
    active: bool,
    source: int = 0,
    counter: int = 0,
    release_all: bool = False,
    nonce: int | None = None,
) -> Any:
    """An ESTOP frame from node ``source``: ``active`` latches, a release clears ``source``'s
    latch only; ``release_all`` (from ``ONBOARD_SOURCE``, the operator's release) clears all.
    The onboard service's frames fold its run ``nonce`` into the CRC (``onboard.bus.estop``)."""
    values = {
        "active": int(active),
        "release_all": int(release_all and not active),
        "source": source & 0xFF,
        "counter": counter % e2e.COUNTER_MODULO,
        "crc": 0,
    }
    n = nonce if source == ONBOARD_SOURCE else None
    return _frame(ID_ESTOP, _with_crc(ID_ESTOP, _by_id()[ID_ESTOP][2].encode(values), n))


# --- module side (the simulated robot, bench tools) ---------------------------------------------


# the STATE frame's status bits: (signal, flag value), plain ints (enum arithmetic is slow and
# the simulated robot encodes 1,200 of these frames a second)
_STATUS_BITS = tuple((name, int(flag)) for name, flag in STATUS_SIGNALS.items())


def encode_state(
    module: int, angle_rad: float, velocity_rad_s: float, status: int, counter: int
) -> Any:
    fid = ID_STATE + module
    status = int(status)
    values = {
        "encoder_angle": _clip(angle_rad, -214748.0, 214748.0),
        "motor_velocity": _clip(velocity_rad_s, -327.67, 327.67),
        "counter": counter & 0xFF,
    }
    for name, flag in _STATUS_BITS:
        values[name] = 1 if status & flag else 0
    # every value is in its signal's range by construction (clipped, bits, masked counter)
    return _frame(fid, _by_id()[fid][2].encode(values, strict=False))


def _encode_vector(fid: int, names: str, v: np.ndarray, limit: float, counter: int) -> Any:
    values = {n: _clip(v[k], -limit, limit) for k, n in enumerate(names.split())}
    values["counter"] = counter & 0xFF
    return _frame(fid, _by_id()[fid][2].encode(values, strict=False))  # clipped above


def encode_accel(module: int, a: np.ndarray, counter: int) -> Any:
    return _encode_vector(ID_ACCEL + module, "ax ay az", a, 65.5, counter)


def encode_gyro(module: int, w: np.ndarray, counter: int) -> Any:
    return _encode_vector(ID_GYRO + module, "gx gy gz", w, 32.7, counter)


def bus_load(bitrate: int = 1_000_000) -> tuple[float, list[tuple[str, float, float]]]:
    """Worst-case load of the DBC at its cycle times: (fraction, [(message, frames/s, bits)]).

    Classic CAN, 11-bit id, worst-case bit stuffing: 8n + 47 + floor((34 + 8n - 1) / 4) bits for n
    data bytes (135 for 8 bytes).
    """
    rows = []
    total = 0.0
    for msg in database().messages:
        n = msg.length
        bits = 8 * n + 47 + (34 + 8 * n - 1) // 4
        rate = 1000.0 / msg.cycle_time if msg.cycle_time else 0.0
        rows.append((msg.name, rate, float(bits)))
        total += rate * bits
    return total / bitrate, rows


def main(argv: list[str] | None = None) -> int:
    """``python -m onboard.bus.codec``: print the worst-case bus load from the DBC."""
    from onboard import cli

    cli.ArgumentParser(prog="python -m onboard.bus.codec", description=main.__doc__).parse_args(
        argv
    )
    load, rows = bus_load()
    kinds: dict[str, list[float]] = {}
    for name, rate, bits in rows:
        key = name.rstrip("0123456789").rstrip("_")
        k = kinds.setdefault(key, [0, 0.0, 0.0])
        k[0] += 1
        k[1] += rate
        k[2] += rate * bits
    for key, (count, rate, bps) in kinds.items():
        print(f"{key:10s} x{int(count):2d}  {rate:7.0f} frames/s  {bps / 1e6 * 100:5.1f} %")
    print(f"bus: worst_case_load={100 * load:.1f}% of 1 Mbit/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
