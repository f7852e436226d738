"""End-to-end protection of the commanding frames (MOTOR_CMD, HEARTBEAT, ESTOP), after the
AUTOSAR E2E profiles used on automotive CAN: every protected frame carries a 4-bit alive
counter and a CRC-8 (SAE J1850: polynomial 0x1D, initial value 0xFF, final XOR 0xFF) over a
data ID (the frame's 11-bit identifier, low byte then high byte) and every payload byte but the
CRC. Layout (``docs/bus.md``): the CRC is the frame's last byte, the counter the low nibble of
the byte before it (its high nibble is zero).

A run nonce (16 bits, chosen by the sender at each start and carried in its HEARTBEAT) is
folded into the CRC of the frames that command the robot (MOTOR_CMD, and the onboard service's
own ESTOP frames) as two more data-ID bytes, low byte first: a frame recorded in another run, or
replayed after its run ended, fails the CRC under the nonce the modules follow.

``protect`` fills in counter and CRC; ``check`` tells whether a frame's CRC holds;
``CounterCheck`` is the receiver's counter state machine for one identifier (the module
firmware's: ``sim/hardware/module_firmware.py``): it also tells a second sender from a lost frame.
"""

from __future__ import annotations

from enum import Enum

CRC_POLY = 0x1D
COUNTER_MODULO = 16
MAX_DELTA = 3  # a counter may skip at most two values (two frames lost) and still be accepted


def _table() -> tuple[int, ...]:
    out = []
    for byte in range(256):
        c = byte
        for _ in range(8):
            c = ((c << 1) ^ CRC_POLY) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        out.append(c)
    return tuple(out)


_CRC_TABLE = _table()


def _register(data: bytes, crc: int = 0xFF) -> int:
    t = _CRC_TABLE
    for b in data:
        crc = t[crc ^ b]
    return crc


def crc8(data: bytes, crc: int = 0xFF) -> int:
    """CRC-8 SAE J1850 of ``data`` (check value of b"123456789": 0x4B)."""
    return _register(data, crc) ^ 0xFF


def _crc_of(frame_id: int, body: bytes, nonce: int | None) -> int:
    return crc8(_data_id(frame_id, nonce) + body)


def _data_id(frame_id: int, nonce: int | None) -> bytes:
    out = bytes((frame_id & 0xFF, (frame_id >> 8) & 0x07))
    return out if nonce is None else out + bytes((nonce & 0xFF, (nonce >> 8) & 0xFF))


def nonce_changes_crc(frame_id: int, nonce: int) -> bool:
    """Whether ``nonce`` changes every CRC on ``frame_id``: the CRC's 8-bit register after the
    data ID differs with and without it. (For about one nonce in 256 it does not, and then the
    frames of a sender without the nonce would check; ``commander.new_nonce`` avoids those.) Two
    nonces leave the same register for one identifier in 256: the CRC-8 gives each identifier
    256 effective nonce values (``docs/safety.md``)."""
    return _register(_data_id(frame_id, None)) != _register(_data_id(frame_id, nonce))


def protect(frame_id: int, payload: bytes, counter: int, nonce: int | None = None) -> bytes:
    """``payload`` (every byte of the frame but the last two) + counter byte + CRC byte; with
    ``nonce``, the run nonce is part of the CRC's data ID (not transmitted)."""
    body = bytes(payload) + bytes((counter % COUNTER_MODULO,))
    return body + bytes((_crc_of(frame_id, body, nonce),))


def check(frame_id: int, data: bytes, nonce: int | None = None) -> bool:
    """True when ``data``'s CRC byte is right for ``frame_id`` (and ``nonce``, for the frames
    that fold it in) and its counter byte's high nibble is zero."""
    if len(data) < 2 or data[-2] & 0xF0:
        return False
    return _crc_of(frame_id, bytes(data[:-1]), nonce) == data[-1]


def counter_of(data: bytes) -> int:
    return data[-2] & 0x0F


MAX_JUMP = 8  # a forward jump of up to this many is lost frames; beyond it the counter went back


class Verdict(Enum):
    OK = "ok"
    BAD_CRC = "bad crc"
    REPEATED = "repeated"  # the same frame again: a stale or replayed frame
    WRONG_SEQUENCE = "wrong sequence"  # MAX_DELTA..MAX_JUMP - 1 frames lost
    # proof of a second sender: the same counter with another payload, or a counter that went
    # back (CAN never reorders one sender's frames of one identifier)
    CONFLICT = "conflict"


class CounterCheck:
    """A receiver's view of one identifier's counter. The first frame after ``reset`` (start,
    or a timeout) synchronises; after that a frame is accepted when its counter advanced by
    1..MAX_DELTA. A forward jump up to MAX_JUMP is rejected and resynchronises on that frame; the
    same counter again is a repeat when the payload is the same and a conflict when it is not,
    and a counter that went back is a conflict (both: a second sender on this identifier)."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.last_data = b""

    def reset(self) -> None:
        self.last = None

    def verdict(self, frame_id: int, data: bytes, nonce: int | None = None) -> Verdict:
        if not check(frame_id, data, nonce):
            return Verdict.BAD_CRC
        c = counter_of(data)
        last, last_data = self.last, self.last_data
        if last is None:
            self.last, self.last_data = c, bytes(data)
            return Verdict.OK
        delta = (c - last) % COUNTER_MODULO
        if delta == 0:
            return Verdict.REPEATED if bytes(data) == last_data else Verdict.CONFLICT
        if delta > MAX_JUMP:
            return Verdict.CONFLICT
        self.last, self.last_data = c, bytes(data)
        return Verdict.OK if delta <= MAX_DELTA else Verdict.WRONG_SEQUENCE
