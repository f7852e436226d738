"""CPU wake-up latency request (Linux PM QoS, ``/dev/cpu_dma_latency``).

While the file is held open with a value written to it, the kernel keeps every CPU out of idle
states whose exit latency is above that many microseconds; 0 keeps them polling instead of
halting. The standard real-time setting (``cyclictest`` takes it by default): a control loop that
sleeps between ticks otherwise comes back to cold caches and predictors, and in a virtual machine
every halt is an exit to the host. The cost is power: idle CPUs spin. Off unless
``[control] cpu_dma_latency_us`` is set (``docs/onboard.md``).
"""

from __future__ import annotations

import logging
import os
import struct

log = logging.getLogger("onboard.latency")

PATH = "/dev/cpu_dma_latency"


class LatencyRequest:
    """Holds a PM QoS request for its lifetime; never raises (a warning says why not held)."""

    def __init__(self, us: int, path: str = PATH) -> None:
        self.us = us
        self.held = False
        self._fd: int | None = None
        if us < 0:
            return
        try:
            fd = os.open(path, os.O_WRONLY)
        except OSError as err:
            log.warning("cpu_dma_latency_us=%d not applied: cannot open %s (%s)", us, path, err)
            return
        try:
            os.write(fd, struct.pack("=i", us))
        except OSError as err:
            os.close(fd)
            log.warning("cpu_dma_latency_us=%d not applied: writing %s failed (%s)", us, path, err)
            return
        self._fd, self.held = fd, True
        log.info("holding a %d us CPU wake-up latency request (%s)", us, path)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the file drops the request
            self._fd, self.held = None, False
