"""The service's telemetry: one JSON line per control tick and the raw bus log, one directory per
run (``docs/onboard.md``).

Every run writes into a new directory ``<telemetry.dir>/run-NNNN`` (``run.json``, ``ticks.jsonl``,
``bus.log``; ``latest`` links to the newest), so a restart never truncates an earlier run. All
file work happens on a writer thread: the control path only puts records and frames on a bounded
queue, never waits and never raises. A directory that cannot be created, a full or read-only
disk, or a writer that stopped making progress is a telemetry fault (``onboard.safety``,
report-only: control goes on) with what was dropped counted; the writer retries every
``retry_s``. ``close`` waits at most ``timeout_s`` for the writer, so a stuck disk cannot hold up
a shutdown.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from onboard.last_state import FILE as LAST_STATE_FILE
from onboard.robot.layout import OBS_SLICES

log = logging.getLogger(__name__)

QUEUE_ITEMS = 2_000  # tick lines and frame batches: 40 s at 50 batches/s
BATCH_FRAMES = 20_000  # frames waiting for the next flush at most (a flood's excess is counted)
STUCK_S = 2.0  # a writer with work that made no progress for this long is stuck


def run_dirs(directory: str | Path) -> list[Path]:
    """The run directories under a telemetry directory, oldest first."""
    root = Path(directory)
    runs = [p for p in root.glob("run-*") if p.is_dir() and p.name[4:].isdigit()]
    return sorted(runs, key=lambda p: int(p.name[4:]))


def latest_run(directory: str | Path) -> Path:
    """The newest run directory (``FileNotFoundError`` when there is none)."""
    runs = run_dirs(directory)
    if not runs:
        raise FileNotFoundError(f"no telemetry run under {directory}")
    return runs[-1]


def _new_run_dir(root: Path) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    runs = run_dirs(root)
    n = int(runs[-1].name[4:]) + 1 if runs else 1
    for k in range(n, n + 1000):
        path = root / f"run-{k:04d}"
        try:
            path.mkdir()  # exclusive: two services never share a run
        except FileExistsError:
            continue
        link = root / "latest"
        with contextlib.suppress(OSError):  # a convenience only
            tmp = root / f".latest-{os.getpid()}"
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(path.name)
            tmp.replace(link)
        return path
    raise OSError(f"cannot create a new run directory under {root}")


# the "v" of every ticks.jsonl record (docs/telemetry.schema.json); 2 added stall_kicks
TELEMETRY_VERSION = 2


def obs_summary(y: np.ndarray) -> dict[str, Any]:
    """The telemetry's summary of an observation (``docs/layout.md``): rest-length range in
    units of b, the largest bar angular velocity, the reduced waypoint direction in degrees."""
    rest = y[OBS_SLICES["rest_length_b"]]
    omega = y[OBS_SLICES["bar_omega_rad_s"]]
    goal = y[OBS_SLICES["waypoint_dir"]]
    return {
        "rest_b": [float(rest.min()), float(rest.max())],
        "omega_max": float(np.abs(omega).max()),
        "nu_deg": math.degrees(math.atan2(float(goal[1]), float(goal[0]))),
    }


def jsonable(x: Any) -> Any:
    """Telemetry values for JSON: arrays to lists, floats rounded to 0.1 mm / 0.1 ms; NaN and
    infinities (not JSON) become null."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return [_num(float(v)) for v in x.ravel()]
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, float | np.floating):
        return _num(float(x))
    if isinstance(x, np.integer | np.bool_):
        return x.item()
    return x


def _num(v: float) -> float | None:
    return round(v, 4) if math.isfinite(v) else None


def candump_line(ts: float, channel: str, fid: int, data: bytes, flags: int, rx: bool) -> str:
    """One frame in candump's log format (``can.LogReader`` reads it): extended ids as 8 hex
    digits, remote frames as ``R``; ``R``/``T`` at the end for received/transmitted."""
    ident = f"{fid:08X}" if flags & 1 else f"{fid:03X}"
    body = "R" if flags & 2 else data.hex().upper()
    return f"({ts:.6f}) {channel} {ident}#{body} {'R' if rx else 'T'}\n"


class LineFile:
    """An append-only file written in whole lines: each ``write`` lands whole or not at all. A
    short or failed write (a full disk) is cut back to the end of the last whole write, so a
    reader never sees a truncated JSON line (``os.write`` on an ``O_APPEND`` descriptor, no
    buffer in between)."""

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self.size = os.fstat(self.fd).st_size

    def write(self, text: str) -> None:
        data = text.encode()
        done = 0
        try:
            while done < len(data):
                done += os.write(self.fd, data[done:])
        except OSError:
            with contextlib.suppress(OSError):
                os.ftruncate(self.fd, self.size)
            raise
        self.size += len(data)

    def close(self) -> None:
        os.close(self.fd)


class Telemetry:
    def __init__(
        self,
        directory: Path,
        bus_log: bool,
        *,
        channel: str = "can0",
        run_info: dict[str, Any] | None = None,
        retry_s: float = 5.0,
        epoch_s: float | None = None,
        live: Any = None,
    ) -> None:
        self.root = Path(directory)
        # the wall-clock time (Unix epoch) of the service clock's 0: the bus log is stamped
        # epoch_s + clock time, on the wall clock's scale and still monotonic within a run
        self.epoch_s = time.time() if epoch_s is None else float(epoch_s)
        self.live = live  # onboard.foxglove_live.LiveServer: each tick line, from the writer thread
        self.bus_log = bus_log
        self.channel = channel
        self.run_info = run_info or {}
        self.retry_s = retry_s
        self.run_dir: Path | None = None
        self._queue: queue.Queue[tuple[Any, ...] | None] = queue.Queue(QUEUE_ITEMS)
        self._frames: list[tuple[float, int, bytes, int, bool]] = []
        self.dropped_records = 0  # tick lines that never reached the disk
        self.dropped_frames = 0
        self.write_errors = 0
        self.error = ""  # the last error, while it lasts
        self._dropped_since_write = False  # records or frames lost since the last good write
        self._state_failed = False
        self._progress = time.monotonic()
        self._ticks: LineFile | None = None
        self._bus: LineFile | None = None
        self._writer = threading.Thread(target=self._write_loop, name="telemetry", daemon=True)
        self._writer.start()

    # --- control path: never blocks, never raises --------------------------------------------

    def frame(self, ts: float, fid: int, data: bytes, flags: int, rx: bool) -> None:
        """One frame for the raw bus log; collected, and queued as one batch by ``flush``
        (the service's thread only: a queue operation per frame would wake the writer for each)."""
        if not self.bus_log:
            return
        if len(self._frames) >= BATCH_FRAMES:
            self.dropped_frames += 1
            self._dropped_since_write = True
            return
        self._frames.append((ts, fid, data, flags, rx))

    def flush(self) -> None:
        """Hand the frames collected since the last call to the writer (once per tick)."""
        if not self._frames:
            return
        batch, self._frames = self._frames, []
        try:
            self._queue.put_nowait(("f", batch))
        except queue.Full:
            self._drop(0, len(batch))

    def line(self, record: dict[str, Any]) -> None:
        try:
            self._queue.put_nowait(("t", record))
        except queue.Full:
            self._drop(1, 0)

    def save_state(self, doc: dict[str, Any]) -> None:
        """The spools' state for the next run's start-up check (``onboard.last_state``),
        written by the writer thread to ``<dir>/last-state.json`` (atomically: whole or the
        previous one)."""
        with contextlib.suppress(queue.Full):  # the next one a second later will do
            self._queue.put_nowait(("s", doc))

    def _drop(self, records: int, frames: int) -> None:
        self.dropped_records += records
        self.dropped_frames += frames
        self._dropped_since_write = True

    def fault(self) -> str | None:
        """Why telemetry is failing now, or None."""
        if self.error:
            return self.error
        if not self._queue.empty() and time.monotonic() - self._progress > STUCK_S:
            return f"writer stuck for {time.monotonic() - self._progress:.0f} s"
        if self._dropped_since_write:  # clears with the next record written whole
            return f"dropped {self.dropped_records} tick lines, {self.dropped_frames} frames"
        return None

    @property
    def faults(self) -> int:
        return self.write_errors + self.dropped_records + self.dropped_frames

    # --- writer thread ------------------------------------------------------------------------

    def _live(self, text: str, record: dict[str, Any], t: float) -> None:
        """A tick line (and the estimate drawn from its ``record``, as written) to the live
        server; a failure there turns it off, once, with a line."""
        try:
            self.live.tick(text, self.epoch_s + t)
            self.live.estimate(record, self.epoch_s + t)
        except Exception as err:  # the live view must never cost the record
            log.error("telemetry: live Foxglove server stopped: %s", err)
            self.live = None

    def _open(self) -> bool:
        if self._ticks is not None:
            return True
        try:
            if self.run_dir is None:
                self.run_dir = _new_run_dir(self.root)
                info = {
                    **self.run_info,
                    "started_unix_s": round(time.time(), 3),
                    "clock_epoch_unix_s": round(self.epoch_s, 6),  # bus.log = this + tick t
                    "pid": os.getpid(),
                }
                (self.run_dir / "run.json").write_text(json.dumps(info, indent=1) + "\n")
            self._ticks = LineFile(self.run_dir / "ticks.jsonl")
            if self.bus_log:
                self._bus = LineFile(self.run_dir / "bus.log")
            if self.error:
                log.warning("telemetry: writing again to %s", self.run_dir)
            self.error = ""
            return True
        except Exception as err:  # OSError, and whatever a broken filesystem raises
            self._fail(f"cannot open telemetry in {self.root}: {err}")
            self._close_files()
            return False

    def _fail(self, why: str) -> None:
        self.write_errors += 1
        if not self.error:
            log.error("telemetry: %s; control goes on, retrying every %.0f s", why, self.retry_s)
        self.error = why

    def _close_files(self) -> None:
        for f in (self._ticks, self._bus):
            if f is not None:
                with contextlib.suppress(Exception):
                    f.close()
        self._ticks = self._bus = None

    def _write_loop(self) -> None:
        next_try = 0.0
        while True:
            item = self._queue.get()
            if item is None:
                break
            self._progress = time.monotonic()
            if item[0] == "s":
                self._write_state(item[1])
                continue
            if self._ticks is None and time.monotonic() >= next_try:
                if not self._open():
                    next_try = time.monotonic() + self.retry_s
            if self._ticks is None:
                self._drop(int(item[0] == "t"), len(item[1]) if item[0] == "f" else 0)
                continue
            try:
                if item[0] == "t":
                    record = item[1]
                    if isinstance(record.get("obs"), np.ndarray):
                        record["obs"] = obs_summary(record["obs"])
                    plain = jsonable(record)
                    text = json.dumps(plain, separators=(",", ":"))
                    self._ticks.write(text + "\n")
                    self._dropped_since_write = False
                    if self.live is not None:
                        self._live(text, plain, float(record.get("t", 0.0)))
                elif self._bus is not None:
                    ch, e = self.channel, self.epoch_s
                    self._bus.write(
                        "".join(
                            candump_line(e + ts, ch, fid, data, flags, rx)
                            for ts, fid, data, flags, rx in item[1]
                        )
                    )
            except Exception as err:  # a full disk must not stop the robot
                self._drop(int(item[0] == "t"), len(item[1]) if item[0] == "f" else 0)
                self._fail(f"cannot write to {self.run_dir}: {err}")
                self._close_files()
                next_try = time.monotonic() + self.retry_s
        self._close_files()

    def _write_state(self, doc: dict[str, Any]) -> None:
        try:
            tmp = self.root / f".last-state-{os.getpid()}.json"
            tmp.write_text(json.dumps(doc) + "\n")
            os.replace(tmp, self.root / LAST_STATE_FILE)
        except Exception as err:  # noqa: BLE001 - the next start then checks an older state
            self.write_errors += 1
            if not self._state_failed:  # once: it is retried every second
                log.warning("telemetry: cannot write %s in %s: %s", LAST_STATE_FILE, self.root, err)
            self._state_failed = True
        else:
            self._state_failed = False

    def write_summary(self, summary: dict[str, Any], timeout_s: float = 0.5) -> bool:
        """``summary.json`` in the run directory (the service's counters and timings at exit,
        for programs that started it: ``sim.hil``); a failure is logged, never raised, and a
        disk that does not answer within ``timeout_s`` is given up on (False): a hung disk must
        not keep the process from exiting."""
        run_dir = self.run_dir
        if run_dir is None:
            return True
        text = json.dumps(jsonable(summary), indent=1) + "\n"

        def write() -> None:
            try:
                (run_dir / "summary.json").write_text(text)
            except OSError as err:
                log.warning("telemetry: cannot write the summary: %s", err)

        th = threading.Thread(target=write, name="telemetry-summary", daemon=True)
        th.start()
        th.join(timeout_s)
        if th.is_alive():
            log.error("telemetry: the summary could not be written within %.1f s", timeout_s)
            return False
        return True

    def close(self, timeout_s: float = 1.0) -> bool:
        """Let the writer finish what is queued; False when it did not within ``timeout_s`` in
        all (it is a daemon thread: the process can still exit)."""
        end = time.monotonic() + timeout_s
        self.flush()
        try:
            self._queue.put(None, timeout=timeout_s)
        except queue.Full:
            return False
        self._writer.join(max(0.0, end - time.monotonic()))
        if self._writer.is_alive():
            log.error("telemetry: the writer did not finish within %.1f s; giving up", timeout_s)
            return False
        return True


def live_server(port: int) -> Any:
    """The live Foxglove server of ``[telemetry] foxglove_port`` (None when off); one that cannot
    start (no telemetry extra, the port taken) is one error line, and the service runs without."""
    if not port:
        return None
    try:
        from onboard.foxglove_live import LiveServer

        server = LiveServer(port, name="superball-onboard")
    except Exception as err:  # MissingExtraError, the port in use, ...
        log.error("telemetry: no live Foxglove server on port %d: %s", port, err)
        return None
    log.info("telemetry: live Foxglove server on ws://127.0.0.1:%d", server.port)
    return server
