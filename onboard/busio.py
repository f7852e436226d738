"""Bus I/O for the service: open (and reopen) the configured bus, drain and decode every frame
into the ``SensorTable``, send commands, count and (rate-limited) log everything that goes wrong,
and mirror all traffic into the raw bus log. Never raises on the control path.

Reading is bounded: ``drain`` stops at its time budget, whatever is still arriving, so a flood
cannot starve the control tick (what it leaves waits in the transport's queue). A frame on an
identifier only the service sends that the modules would act on (a MOTOR_CMD that checks under
the service's run nonce, a HEARTBEAT with a valid CRC, an ESTOP of the service's source under its
nonce) is counted as foreign in the table: someone else is commanding the robot. Frames the
modules reject (bad CRC, wrong length, remote frames) are only counted and logged: they move
nothing, so they must not stop the robot either. ESTOP frames go to the table's latches by the
modules' own rule (``onboard.bus.estop``), malformed activations included."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from onboard.bus import codec, e2e
from onboard.bus.transport import BusConfig, open_bus
from onboard.constants import ID_ESTOP, ONBOARD_SOURCE
from onboard.sensing import SensorTable

log = logging.getLogger(__name__)

# the raw bus log: (timestamp, identifier, data, flags (1 extended, 2 remote, 4 error), received)
FrameLogger = Callable[[float, int, bytes, int, bool], None]
SEND_TIMEOUT_S = 0.005  # a transmit queue that stays full this long is a send error, not a stall


class RateLimitedLog:
    """At most one message per key per ``every_s``; counts what it suppressed."""

    def __init__(self, logger: logging.Logger, every_s: float = 2.0) -> None:
        self.logger, self.every = logger, every_s
        self.last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}

    def log(self, level: int, key: str, msg: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self.last.get(key, -1e9) >= self.every:
            n = self.suppressed.pop(key, 0)
            self.logger.log(level, msg + (f" (+{n} similar)" if n else ""), *args)
            self.last[key] = now
        else:
            self.suppressed[key] = self.suppressed.get(key, 0) + 1

    def warning(self, key: str, msg: str, *args: Any) -> None:
        self.log(logging.WARNING, key, msg, *args)

    def error(self, key: str, msg: str, *args: Any) -> None:
        self.log(logging.ERROR, key, msg, *args)


class BusIO:
    """The bus into the ``SensorTable``: on the robot the table's one writer (frames, foreign
    senders, e-stop latches and their release); the service and the controller read it."""

    def __init__(
        self,
        cfg: BusConfig,
        table: SensorTable,
        bus_logger: FrameLogger | None = None,
        stamp: Callable[[codec.Decoded], float] | None = None,
        now: Callable[[], float] | None = None,
    ) -> None:
        """``stamp``: the time base of a received frame's data (the clock's); ``now``: the
        time stamped on the raw bus log's lines (the clock's time, for every frame in and out,
        so the log has one time base)."""
        self.cfg = cfg
        self.stamp = stamp or (lambda d: time.monotonic())
        self.now = now or time.monotonic
        self.table = table
        self.bus: Any = None
        self.logger = bus_logger
        self.rl = RateLimitedLog(log)
        self.bad_frames = 0
        self.rejected_values = 0
        self.send_errors = 0
        self.recv_errors = 0
        self.frames_in = 0
        self.saturated_values = 0  # of rejected_values: saturated IMU readings (impacts)
        self.frames_out = 0
        self.last_error = ""
        self._next_open = 0.0
        self.nonce: int | None = None  # the run nonce of the frames the service sends

    def release_estops(self) -> None:
        """The operator's release, once the controller allows it (``Service.tick``)."""
        self.table.release_estops()

    def ensure_open(self) -> bool:
        if self.bus is not None:
            return True
        if time.monotonic() < self._next_open:
            return False
        try:
            self.bus = open_bus(self.cfg)
            log.info("bus: opened %s %s", self.cfg.interface, self.cfg.channel)
            return True
        except Exception as err:  # python-can raises several kinds on open
            self.last_error = f"bus open failed: {err}"
            self.rl.warning(
                "open",
                "bus: cannot open %s %s: %s; retrying",
                self.cfg.interface,
                self.cfg.channel,
                err,
            )
            self._next_open = time.monotonic() + 1.0
            return False

    def _log(self, msg: Any, rx: bool) -> None:
        if self.logger is None:
            return
        try:
            flags = (
                (1 if msg.is_extended_id else 0)
                | (2 if msg.is_remote_frame else 0)
                | (4 if msg.is_error_frame else 0)
            )
            self.logger(self.now(), int(msg.arbitration_id), bytes(msg.data), flags, rx)
        except Exception:  # noqa: BLE001 - a frame that cannot be logged is still handled
            pass

    def handle(self, msg: Any) -> None:
        """Process one received frame (decode, sensor table, foreign commands, e-stops)."""
        self.frames_in += 1
        self._log(msg, True)
        d = codec.decode(msg)
        if isinstance(d, codec.BadFrame):
            if d.arbitration_id == ID_ESTOP and _plain(msg):  # the modules latch it: so do we
                self.table.estop_frame(bytes(msg.data), self.nonce)
            self._bad(d.arbitration_id, d.reason)
            return
        fid, data = int(msg.arbitration_id), bytes(msg.data)
        if d.kind in ("motor_cmd", "heartbeat"):
            if not e2e.check(fid, data, self.nonce if d.kind == "motor_cmd" else None):
                self._bad(fid, f"{d.kind} that fails its end-to-end check (the modules reject it)")
                return
            self.table.note_foreign(fid)
            self.rl.warning(
                "foreign:" + d.kind, "bus: a %s frame 0x%03X the service did not send", d.kind, fid
            )
            return
        if d.kind == "estop":
            if int(d.values["source"]) == ONBOARD_SOURCE and e2e.check(fid, data, self.nonce):
                self.table.note_foreign(fid)  # the service's own e-stop frame, not sent by it
                self.rl.warning("foreign:estop", "bus: an ESTOP frame the service did not send")
            self.table.estop_frame(data, self.nonce)
            return
        reason = self.table.update(d, self.stamp(d))
        if reason is not None:
            self.rejected_values += 1
            if reason.saturated:
                # expected: a bar end striking the ground saturates its IMU for a sample or two
                # (a sensor that stays saturated goes stale and faults in the watchdog)
                self.saturated_values += 1
                self.rl.log(logging.INFO, "saturated", "bus: rejected value: %s", reason)
            else:
                self.rl.warning(f"value:module {reason.module}", "bus: rejected value: %s", reason)

    def _bad(self, fid: int, reason: str) -> None:
        self.bad_frames += 1
        self.rl.warning("bad:" + reason.split(":")[0], "bus: ignored frame 0x%03X: %s", fid, reason)

    def poll(self, timeout_s: float = 0.0) -> Any:
        """Receive one frame (waiting up to ``timeout_s``), process it and return it, or None."""
        if not self.ensure_open():
            return None
        try:
            msg = self.bus.recv(timeout=timeout_s)
        except Exception as err:
            self.recv_errors += 1
            self.last_error = f"bus receive failed: {err}"
            self.rl.warning("recv", "bus: receive failed: %s", err)
            self._reopen()
            return None
        if msg is not None:
            self.handle(msg)
        return msg

    def drain(self, budget_s: float = 0.002, max_frames: int = 5000) -> int:
        """Process the frames already waiting, for at most ``budget_s`` of wall time (and
        ``max_frames``): a flood leaves the rest in the transport's queue."""
        end = time.monotonic() + budget_s
        n = 0
        while n < max_frames and self.poll(0.0) is not None:
            n += 1
            if n % 16 == 0 and time.monotonic() >= end:
                break
        return n

    def send(self, msgs: list[Any], timestamp: float) -> bool:
        if not self.ensure_open():
            return False
        for m in msgs:
            m.timestamp = timestamp
        many = getattr(self.bus, "send_many", None)
        if many is not None and len(msgs) > 1:  # the TCP hub: one write for the batch
            send, batches = many, [msgs]
        else:
            send, batches = (lambda b: self.bus.send(b[0], SEND_TIMEOUT_S)), [[m] for m in msgs]
        ok = True
        for batch in batches:
            try:
                send(batch)
                self.frames_out += len(batch)
                for m in batch:
                    self._log(m, False)
            except Exception as err:
                self.send_errors += len(batch)
                ok = False
                self.last_error = f"bus send failed: {err}"
                self.rl.warning("send", "bus: send failed: %s", err)
        return ok

    def _reopen(self) -> None:
        if self.cfg.interface == "tcp":  # a lost hub connection is not coming back by itself
            self.close()

    def close(self) -> None:
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception:  # noqa: BLE001 - shutting down anyway
                pass
            self.bus = None


def _plain(msg: Any) -> bool:
    """A data frame with an 11-bit identifier (what the modules act on)."""
    return not (
        getattr(msg, "is_extended_id", False)
        or getattr(msg, "is_remote_frame", False)
        or getattr(msg, "is_error_frame", False)
    )
