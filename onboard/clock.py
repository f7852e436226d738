"""Where the service's time comes from.

* ``MonotonicClock``: the robot. Absolute deadlines on ``time.monotonic``; sleeping between ticks.
* ``BusClock``: lock-step with a simulated robot. Time is the simulated time stamped on the
  modules' frames; waiting until ``t`` means receiving until every module that is alive has sent
  its STATE for ``t`` (or, if some are silent, a short wall-clock grace period has passed).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from onboard.bus.codec import Decoded
from onboard.busio import BusIO
from onboard.constants import ID_STATE, N_MODULES, PID_PERIOD_S


class MonotonicClock:
    def __init__(self) -> None:
        self.t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self.t0

    def stamp(self, d: Decoded) -> float:
        """Time base of received data: when it arrived."""
        return self.now()

    def wait_until(self, t: float, io: BusIO, stop: threading.Event | None = None) -> None:
        """Process frames as they come until ``t``."""
        while stop is None or not stop.is_set():
            left = t - self.now()
            if left <= 0:
                io.drain()
                return
            io.poll(min(left, 0.005))


class BusClock:
    """Lock-step time from the modules' frame counters (one count per ``period_s``)."""

    def __init__(
        self, period_s: float = PID_PERIOD_S, grace_s: float = 0.3, start_timeout_s: float = 30.0
    ) -> None:
        self.period_s = period_s
        self.t = 0.0
        self.grace_s = grace_s
        self.start_timeout_s = start_timeout_s
        self.started = False
        self.present: np.ndarray | None = None

    def now(self) -> float:
        return self.t

    def stamp(self, d: Decoded) -> float:
        """Simulated time of a module frame: its 8-bit counter unwrapped next to the clock's time."""
        c = d.values.get("counter")
        if c is None:
            return self.t
        n = self.t / self.period_s
        k = round((n - c) / 256.0) * 256 + int(c)
        return k * self.period_s

    def wait_until(self, t: float, io: BusIO, stop: threading.Event | None = None) -> None:
        table = io.table
        first_new: float | None = None
        limit = time.monotonic() + (self.start_timeout_s if not self.started else 5.0)
        # wait for the modules that answered last tick; silent ones are not waited for again
        expected = (
            self.present if self.present is not None else np.ones(len(table.state_time), bool)
        )
        check = True
        while True:
            if check:  # (only a STATE frame, or a quiet poll, can change the answer)
                have = table.state_time >= t - 1e-9
                if first_new is None and have.any():
                    first_new = time.monotonic()
                if self.started and np.all(have[expected]):
                    break
                if not self.started and have.all():
                    break
            if first_new is not None and time.monotonic() - first_new > self.grace_s:
                break  # some modules fell silent: go on with what there is
            if time.monotonic() > limit or (stop is not None and stop.is_set()):
                break
            msg = io.poll(0.002)
            check = msg is None or _is_state(msg)
        io.drain()
        self.present = table.state_time >= t - 1e-9
        self.started = True
        self.t = t


def _is_state(msg: object) -> bool:
    fid = getattr(msg, "arbitration_id", None)
    return isinstance(fid, int) and ID_STATE <= fid < ID_STATE + N_MODULES
