"""End-to-end protection of the commanding frames (MOTOR_CMD, HEARTBEAT, ESTOP), after the
AUTOSAR E2E profiles used on automotive CAN: every protected frame carries a 4-bit alive
counter and a CRC-8 (SAE J1850: polynomial 0x1D, initial value 0xFF, final XOR 0xFF) over a
data ID (the frame's 11-bit identifier, low byte then high byte) and every payload byte but the
CRC. Layout (``docs/bus.md``): the CRC is the frame's last byte, the counter the low nibble of
the byte before it (its high nibble is zero).

``protect`` fills in counter and CRC; ``check`` tells whether a frame's CRC holds;
``CounterCheck`` is the receiver's counter state machine for one identifier (the module
firmware's: ``sim/module_firmware.py``).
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


def crc8(data: bytes, crc: int = 0xFF) -> int:
    """CRC-8 SAE J1850 of ``data`` (check value of b"123456789": 0x4B)."""
    t = _CRC_TABLE
    for b in data:
        crc = t[crc ^ b]
    return crc ^ 0xFF


def _crc_of(frame_id: int, body: bytes) -> int:
    return crc8(bytes((frame_id & 0xFF, (frame_id >> 8) & 0x07)) + body)


def protect(frame_id: int, payload: bytes, counter: int) -> bytes:
    """``payload`` (every byte of the frame but the last two) + counter byte + CRC byte."""
    body = bytes(payload) + bytes((counter % COUNTER_MODULO,))
    return body + bytes((_crc_of(frame_id, body),))


def check(frame_id: int, data: bytes) -> bool:
    """True when ``data``'s CRC byte is right for ``frame_id`` and its counter byte's high nibble
    is zero."""
    if len(data) < 2 or data[-2] & 0xF0:
        return False
    return _crc_of(frame_id, bytes(data[:-1])) == data[-1]


def counter_of(data: bytes) -> int:
    return data[-2] & 0x0F


class Verdict(Enum):
    OK = "ok"
    BAD_CRC = "bad crc"
    REPEATED = "repeated"  # the same counter again: a stale or replayed frame
    WRONG_SEQUENCE = "wrong sequence"  # more than MAX_DELTA - 1 frames lost, or out of order


class CounterCheck:
    """A receiver's view of one identifier's counter. The first frame after ``reset`` (start,
    or a timeout) synchronises; after that a frame is accepted when its counter advanced by
    1..MAX_DELTA. A wrong sequence is rejected and resynchronises on that frame."""

    def __init__(self) -> None:
        self.last: int | None = None

    def reset(self) -> None:
        self.last = None

    def verdict(self, frame_id: int, data: bytes) -> Verdict:
        if not check(frame_id, data):
            return Verdict.BAD_CRC
        c = counter_of(data)
        last, self.last = self.last, c
        if last is None:
            return Verdict.OK
        delta = (c - last) % COUNTER_MODULO
        if delta == 0:
            return Verdict.REPEATED
        if delta > MAX_DELTA:
            return Verdict.WRONG_SEQUENCE
        return Verdict.OK
