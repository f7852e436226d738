"""The e-stop latches: the one rule the modules' firmware (``sim/hardware/module_firmware.py``) and the
onboard service (``onboard.sensing.SensorTable``) both apply to ESTOP frames, so that they
always agree on which e-stops hold the robot (``docs/bus.md``, ``docs/safety.md``).

* An activation (bit 0 of byte 0 set) latches, whatever its CRC and length: a stop is never
  refused. A well-formed one (4 bytes) latches its source (byte 1); a malformed one (any other
  length, or reserved bits set) latches ``MALFORMED``, which no frame releases: only the
  operator's release does.
* A release (bit 0 clear) needs a well-formed frame, a valid CRC (for the onboard service's
  source: under the run nonce the receiver follows) and a counter that advanced by 1..3 since
  that source's last valid frame (``e2e.CounterCheck``): each release is taken once, and a
  recorded one replayed later is a repeat or out of sequence. It clears its own source;
  ``release_all`` from ``ONBOARD_SOURCE`` (the operator's release through the service) clears
  every latch.
"""

from __future__ import annotations

from enum import Enum

from onboard.bus import e2e
from onboard.constants import ID_ESTOP, ONBOARD_SOURCE

ESTOP_LENGTH = 4
MALFORMED = 256  # the latch of a malformed activation (not a source id: no frame releases it)
_RESERVED_BITS = 0xFC  # byte 0 above active and release_all


class EstopEvent(Enum):
    LATCHED = "latched"
    RELEASED = "released"  # one source's latch
    RELEASED_ALL = "released all"
    REJECTED = "rejected"  # a release that failed its checks (counted by the receiver)


def is_activation(data: bytes) -> bool:
    """Whether an ESTOP frame's payload asks for a stop (bit 0 of byte 0, any length)."""
    return len(data) >= 1 and bool(data[0] & 1)


def well_formed(data: bytes) -> bool:
    return len(data) == ESTOP_LENGTH and not data[0] & _RESERVED_BITS


def source_nonce(source: int, nonce: int | None) -> int | None:
    """The nonce folded into an ESTOP frame's CRC: the run's for the onboard service's frames,
    none for other nodes (a radio e-stop does not follow the service's runs)."""
    return nonce if source == ONBOARD_SOURCE else None


class EstopLatches:
    """Which e-stops are latched, and each source's counter (``take`` for every ESTOP frame)."""

    def __init__(self) -> None:
        self.sources: set[int] = set()
        self._counters: dict[int, e2e.CounterCheck] = {}

    def __bool__(self) -> bool:
        return bool(self.sources)

    def new_run(self) -> None:
        """The receiver follows a new run nonce: the onboard source's counter starts again."""
        self._counters.pop(ONBOARD_SOURCE, None)

    def clear(self) -> None:
        """The operator's release (the service applies it to its own view when it sends one)."""
        self.sources.clear()

    def take(self, data: bytes, nonce: int | None) -> EstopEvent:
        data = bytes(data)
        if is_activation(data):
            if not well_formed(data):
                self.sources.add(MALFORMED)
                return EstopEvent.LATCHED
            source = data[1]
            self.sources.add(source)
            if e2e.check(ID_ESTOP, data, source_nonce(source, nonce)):
                self._counter(source).verdict(ID_ESTOP, data, source_nonce(source, nonce))
            return EstopEvent.LATCHED
        if not well_formed(data):
            return EstopEvent.REJECTED
        source = data[1]
        if source == ONBOARD_SOURCE and nonce is None:
            return EstopEvent.REJECTED  # no run followed: no release of the service's is valid
        verdict = self._counter(source).verdict(ID_ESTOP, data, source_nonce(source, nonce))
        if verdict is not e2e.Verdict.OK:
            return EstopEvent.REJECTED
        if data[0] & 2:
            if source != ONBOARD_SOURCE:
                return EstopEvent.REJECTED
            self.sources.clear()
            return EstopEvent.RELEASED_ALL
        self.sources.discard(source)
        return EstopEvent.RELEASED

    def _counter(self, source: int) -> e2e.CounterCheck:
        return self._counters.setdefault(source, e2e.CounterCheck())
