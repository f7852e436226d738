"""The onboard service: ``python -m onboard.service --config service.toml`` (console script
``superball-onboard``), started by systemd on the robot (``deploy/superball-onboard.service``).

Every PID tick (50 Hz): wait for the tick's deadline while draining the bus, check health
(watchdog), run the 10 Hz policy step every fifth tick, ramp the commanded rest lengths at the rate
limit, run the spool PIDs and send the motor commands; in safe hold, send hold commands instead.
The control path never raises: faults become log lines (rate-limited), a safe hold and telemetry.
SIGTERM stops it cleanly (motors to hold, logs closed); SIGUSR1 latches an e-stop, SIGUSR2
releases it.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import queue
import signal
import socket
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from onboard.bundle import Bundle, load_bundle
from onboard.bus import codec
from onboard.busio import BusIO, RateLimitedLog
from onboard.calibration_file import Calibration, load_calibration
from onboard.clock import BusClock, MonotonicClock
from onboard.config import ServiceConfig, load_config
from onboard.control import ControlResult, PolicyStep
from onboard.errors import BundleError, CalibrationFileError
from onboard.features import FILTER_RATE_HZ
from onboard.latency import LatencyRequest
from onboard.pid import SpoolPid
from onboard.robot.topology import DELTA
from onboard.sensing import Fusion, SensorTable
from onboard.watchdog import Watchdog

log = logging.getLogger("onboard.service")

STATE_INIT, STATE_RUN, STATE_HOLD, STATE_ESTOP = 0, 1, 2, 3
RESYNC_PERIODS = 5  # further behind than this, the scheduler skips ticks rather than bursting


def sd_notify(message: str) -> None:
    """systemd notification (Type=notify, WatchdogSec): a datagram to $NOTIFY_SOCKET."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.connect(addr)
            s.sendall(message.encode())
    except OSError:
        pass


class Telemetry:
    """One JSON line per control tick and the raw bus log.

    The control tick only hands a record (numbers and numpy arrays) to a queue; a writer thread
    rounds, serialises and writes it (flushed every line), so file I/O stays off the control
    path. ``close`` drains the queue before returning: nothing is lost on shutdown.
    """

    def __init__(self, directory: Path, bus_log: bool) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        self.ticks = open(directory / "ticks.jsonl", "w", buffering=1)  # noqa: SIM115 - closed in close()
        self.bus: Any = None
        if bus_log:
            import can

            self.bus = can.Logger(str(directory / "bus.log"))
        self._queue: queue.SimpleQueue[dict[str, Any] | None] = queue.SimpleQueue()
        self.write_errors = 0
        self._writer = threading.Thread(target=self._write_loop, name="telemetry", daemon=True)
        self._writer.start()

    def frame(self, msg: Any) -> None:
        if self.bus is not None:
            self.bus.on_message_received(msg)

    def line(self, record: dict[str, Any]) -> None:
        self._queue.put(record)

    def _write_loop(self) -> None:
        while (record := self._queue.get()) is not None:
            if isinstance(record.get("obs"), np.ndarray):
                record["obs"] = obs_summary(record["obs"])
            try:
                self.ticks.write(json.dumps(_jsonable(record), separators=(",", ":")) + "\n")
            except Exception as err:  # a full disk must not stop the robot
                self.write_errors += 1
                if self.write_errors == 1:
                    log.error("telemetry: cannot write %s: %s", self.ticks.name, err)

    def close(self) -> None:
        self._queue.put(None)
        self._writer.join()
        self.ticks.close()
        if self.bus is not None:
            self.bus.stop()


def obs_summary(y: np.ndarray) -> dict[str, Any]:
    """The telemetry's summary of an observation (``docs/layout.md``): rest-length range in
    units of b, the largest bar angular velocity, the reduced waypoint direction in degrees."""
    return {
        "rest_b": [float(y[1:25].min()), float(y[1:25].max())],
        "omega_max": float(np.abs(y[25:43]).max()),
        "nu_deg": math.degrees(math.atan2(float(y[44]), float(y[43]))),
    }


def _jsonable(x: Any) -> Any:
    """Telemetry values for JSON: arrays to lists, floats rounded to 0.1 mm / 0.1 ms."""
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return [round(float(v), 4) for v in x.ravel()]
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float | np.floating):
        return round(float(x), 4)
    if isinstance(x, np.integer | np.bool_):
        return x.item()
    return x


class Service:
    def __init__(self, cfg: ServiceConfig) -> None:
        self.cfg = cfg
        self.period = 1.0 / cfg.control.pid_rate_hz
        self.control_every = round(cfg.control.pid_rate_hz / cfg.control.rate_hz)
        self.telemetry = Telemetry(Path(cfg.telemetry.dir), cfg.telemetry.bus_log)
        self.table = SensorTable()
        self.clock: BusClock | MonotonicClock = (
            BusClock(period_s=self.period) if cfg.control.clock == "bus" else MonotonicClock()
        )
        self.io = BusIO(cfg.bus, self.table, self.telemetry.frame, self.clock.stamp)
        self.watchdog = Watchdog(cfg.limits.stale_s, cfg.limits.resume_ticks)
        self.rl = RateLimitedLog(log)
        self.stop = threading.Event()
        self.local_estop = False
        self.bundle: Bundle | None = None
        self.calib: Calibration | None = None
        self.file_faults: list[str] = []
        self._next_load = 0.0
        self.policy: PolicyStep | None = None
        self.fusion: Fusion | None = None
        self.pid: SpoolPid | None = None
        self.setpoint_m: np.ndarray | None = None
        self.targets_m: np.ndarray | None = None
        self.last_result: ControlResult | None = None
        self.latency = LatencyRequest(-1)  # held by run()
        if abs(cfg.control.pid_rate_hz - FILTER_RATE_HZ) > 1e-9:
            log.warning(
                "control.pid_rate_hz %.0f: the classifier's gravity filter was trained at %.0f Hz "
                "(onboard.features); expect a less accurate bottom-triangle estimate",
                cfg.control.pid_rate_hz,
                FILTER_RATE_HZ,
            )
        self.ticks = 0
        self.control_ticks = 0
        self.overruns = 0
        # bounded: the service runs for days; percentiles come from the last 100k ticks
        self.compute_s: deque[float] = deque(maxlen=100_000)
        self.control_compute_s: deque[float] = deque(maxlen=20_000)
        self.control_cpu_s: deque[float] = deque(maxlen=20_000)  # CPU time of the same ticks
        # wall time of each part of the control ticks, summed (the benchmark prints the means)
        self.section_s = dict.fromkeys(("checks", "policy", "pid", "send", "report"), 0.0)
        self._estop_announced = False
        self.skipped_ticks = 0
        self._load_files()

    # --- files ---------------------------------------------------------------------------------

    def _load_files(self) -> None:
        faults = []
        if self.calib is None:
            try:
                self.calib = load_calibration(self.cfg.files.calibration or None)
                self.fusion = Fusion(self.calib.spools, self.calib.imu_rotation)
                self.pid = SpoolPid(**self.calib.pid_arrays())
                log.info("calibration: loaded %s", self.calib.source)
            except CalibrationFileError as err:
                faults.append("calibration")
                log.error("calibration: %s; holding until it is fixed", err)
        if self.bundle is None:
            try:
                self.bundle = load_bundle(self.cfg.files.bundle)
                b = self.bundle.bar_length_m
                lim = self.cfg.limits
                self.policy = PolicyStep(
                    self.bundle,
                    math.radians(self.cfg.control.heading_deg),
                    self.cfg.control.debounce,
                    (lim.rest_min_b * b, lim.rest_max_b * b),
                )
                log.info(
                    "bundle: loaded %s (%s)",
                    self.cfg.files.bundle,
                    self.bundle.manifest.get("controller"),
                )
            except BundleError as err:
                faults.append("bundle")
                log.error("bundle: %s; holding until it is fixed", err)
        self.file_faults = faults
        self._next_load = time.monotonic() + self.cfg.files.retry_s

    # --- one PID tick ----------------------------------------------------------------------------

    def tick(self, t: float) -> None:
        start = time.perf_counter()
        start_cpu = time.thread_time()
        if self.file_faults and time.monotonic() >= self._next_load:
            self._load_files()
        faults = list(self.file_faults)
        faults += self.watchdog.sensor_faults(self.table, t)
        if self.local_estop:
            faults.append("estop(local)")
        if isinstance(self.clock, MonotonicClock):
            late = self.clock.now() - t
            if late > self.cfg.limits.deadline_miss_periods * self.period:
                faults.append(f"deadline({1000 * late:.0f} ms late)")
        measured = self.calib.spools.rest_length(self.table.encoder_rad) if self.calib else None
        control = self.ticks % self.control_every == 0
        t_checks = time.perf_counter()
        sensors_ok = not any(f.split(":")[0] in ("stale", "imu_stale", "invalid") for f in faults)
        if self.fusion is not None:
            if sensors_ok:
                self.fusion.track(self.table, self.period)
            else:  # start again from the accelerometers when the data is healthy again
                self.fusion.gravity.reset()
        if control and sensors_ok and self.policy is not None and self.fusion is not None:
            res = self.policy.step(self.fusion.fuse(self.table, measured))
            self.last_result = res
            if res.fault:
                faults.append(res.fault)
            elif res.targets_m is not None:
                self.targets_m = res.targets_m
        t_policy = time.perf_counter()
        hold = self.watchdog.update(faults)
        if faults:
            self.rl.warning(
                "faults:" + ",".join(f.split(":")[0] for f in faults),
                "safe hold: %s",
                "; ".join(faults),
            )
        sent_ok = True
        t_pid = t_policy  # replaced just before the commands are sent
        if hold or measured is None or self.pid is None or self.calib is None:
            if measured is not None:
                self.setpoint_m = measured.copy()
                self.targets_m = None
            if self.pid is not None:
                self.pid.reset()
            if self.policy is not None and faults:
                self.policy.reset()
            t_pid = time.perf_counter()
            sent_ok = self.io.send(codec.encode_motor_cmds(np.zeros(24), np.ones(24, bool)), t)
        else:
            if self.setpoint_m is None:
                self.setpoint_m = measured.copy()
            if self.targets_m is not None:
                step = self.cfg.limits.rate_m_s * self.period
                self.setpoint_m = self.setpoint_m + np.clip(
                    self.targets_m - self.setpoint_m, -step, step
                )
            theta_target = self.calib.spools.angle(self.setpoint_m)
            vel = self.pid.update(theta_target, self.table.encoder_rad, self.period)
            t_pid = time.perf_counter()
            sent_ok = self.io.send(codec.encode_motor_cmds(vel, np.zeros(24, bool)), t)
        if not sent_ok:
            self.rl.warning("send", "bus: commands not sent")
        t_send = time.perf_counter()
        if control:
            state = (
                STATE_ESTOP
                if (self.local_estop or self.table.estop_active)
                else STATE_HOLD
                if hold
                else STATE_RUN
            )
            self.io.send([codec.encode_heartbeat(state, self.control_ticks, len(faults))], t)
            if self.local_estop or self._estop_announced:
                # while latched, repeat it at 10 Hz; on release, tell the modules once
                self.io.send([codec.encode_estop(self.local_estop, 1)], t)
                self._estop_announced = self.local_estop
            self._telemetry(t, hold, faults, measured)
            self.control_ticks += 1
            sd_notify("WATCHDOG=1")
        self.ticks += 1
        spent = time.perf_counter() - start
        self.compute_s.append(spent)
        if control:
            self.control_compute_s.append(spent)
            self.control_cpu_s.append(time.thread_time() - start_cpu)
            sec = self.section_s
            sec["checks"] += t_checks - start
            sec["policy"] += t_policy - t_checks
            sec["pid"] += t_pid - t_policy
            sec["send"] += t_send - t_pid
            sec["report"] += start + spent - t_send
        if spent > self.period:
            self.overruns += 1

    def _telemetry(
        self, t: float, hold: bool, faults: list[str], measured: np.ndarray | None
    ) -> None:
        r = self.last_result
        rec: dict[str, Any] = {
            "t": round(t, 4),
            "tick": self.control_ticks,
            "hold": hold,
            "faults": faults,
            "overruns": self.overruns,
            "bad_frames": self.io.bad_frames,
            "rejected_values": self.io.rejected_values,
            "send_errors": self.io.send_errors,
        }
        if r is not None:
            rec["mu_raw"] = r.raw_face
            rec["mu"] = r.face
            if r.remap is not None:
                rec["j"] = r.remap.j
                rec["face_type"] = "delta" if r.remap.face_type == DELTA else "lambda"
                rec["reflect"] = r.remap.reflect
            if r.observation is not None:
                rec["obs"] = r.observation  # summarised by the writer thread (obs_summary)
        if self.policy is not None and self.policy.tracker is not None:
            rec["edge_crossings"] = self.policy.tracker.crossings
        # the arrays are handed over, not copied: the service only ever rebinds these names to
        # new arrays (setpoint + step, measured.copy(), a new result), never writes into them
        if self.setpoint_m is not None:
            rec["setpoint_m"] = self.setpoint_m
        if self.targets_m is not None:
            rec["targets_m"] = self.targets_m
        if measured is not None:
            rec["measured_m"] = measured
        self.telemetry.line(rec)

    # --- loop ------------------------------------------------------------------------------------

    def _announce(self) -> None:
        """Lock-step: send INIT heartbeats until the modules start talking (they wait for one)."""
        next_hb = 0.0
        while not self.stop.is_set() and not np.isfinite(self.table.state_time).any():
            if time.monotonic() >= next_hb:
                self.io.send([codec.encode_heartbeat(STATE_INIT, 0, 0)], 0.0)
                next_hb = time.monotonic() + 0.2
            self.io.poll(0.01)

    def run(self) -> int:
        self.latency = LatencyRequest(self.cfg.control.cpu_dma_latency_us)
        sd_notify("READY=1")
        k = 0
        try:
            if isinstance(self.clock, BusClock):
                self._announce()
            while not self.stop.is_set():
                t = k * self.period
                if self.cfg.duration_s and t > self.cfg.duration_s:
                    break
                self.clock.wait_until(t, self.io, self.stop)
                if self.stop.is_set():
                    break
                self.tick(t)
                k += 1
                if isinstance(self.clock, MonotonicClock):
                    behind = int(self.clock.now() / self.period) - k
                    if behind > RESYNC_PERIODS:  # a long stall: skip ahead instead of bursting
                        self.skipped_ticks += behind
                        self.rl.warning(
                            "resync", "scheduler: %d ticks behind, skipping ahead", behind
                        )
                        k += behind
        finally:
            sd_notify("STOPPING=1")
            self.io.send(codec.encode_motor_cmds(np.zeros(24), np.ones(24, bool)), self.clock.now())
            self.io.close()
            self.telemetry.close()
            self.latency.release()
        return 0

    def summary(self) -> dict[str, float]:
        def pct(values: deque[float], q: float) -> float:
            x = sorted(values) or [0.0]
            return 1000 * x[min(len(x) - 1, int(q * (len(x) - 1)))]

        return {
            "ticks": self.ticks,
            "control_ticks": self.control_ticks,
            "overruns": self.overruns,
            "skipped_ticks": self.skipped_ticks,
            "holds": self.watchdog.hold_events,
            "bad_frames": self.io.bad_frames,
            "pid_tick_p50_ms": pct(self.compute_s, 0.5),
            "pid_tick_p99_ms": pct(self.compute_s, 0.99),
            "control_tick_p50_ms": pct(self.control_compute_s, 0.5),
            "control_tick_p99_ms": pct(self.control_compute_s, 0.99),
            "control_tick_cpu_p50_ms": pct(self.control_cpu_s, 0.5),
            "control_tick_cpu_p99_ms": pct(self.control_cpu_s, 0.99),
            "peak_rss_mib": peak_rss_mib(),
            "cpu_dma_latency_us": self.latency.us if self.latency.held else -1,
            **self._stage_means(),
            **{
                f"section_{k}_ms": 1000 * v / max(1, self.control_ticks)
                for k, v in self.section_s.items()
            },
        }

    def _stage_means(self) -> dict[str, float]:
        """Mean wall time of each policy-step stage, ms (classify, select, observe, policy)."""
        p = self.policy
        if p is None or p.stage_n == 0:
            return {}
        return {f"stage_{k}_ms": 1000 * v / p.stage_n for k, v in p.stage_s.items()}


def peak_rss_mib() -> float:
    """Peak resident memory of this process (VmHWM), MiB; NaN where /proc is unavailable."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="superball-onboard",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config", type=Path, default=None, help="service TOML (default: built-in defaults)"
    )
    p.add_argument(
        "--duration", type=float, default=None, help="stop after this many seconds (0: never)"
    )
    p.add_argument("--log-level", default="INFO")
    a = p.parse_args(argv)
    logging.basicConfig(
        level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        cfg = load_config(a.config)
    except (OSError, ValueError) as err:
        log.error("configuration: %s", err)
        return 2
    if a.duration is not None:
        from dataclasses import replace

        cfg = replace(cfg, duration_s=a.duration)
    svc = Service(cfg)

    def on_term(*_: Any) -> None:
        svc.stop.set()

    def on_estop(signum: int, *_: Any) -> None:
        svc.local_estop = signum == signal.SIGUSR1
        log.warning("e-stop %s", "latched" if svc.local_estop else "released")

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    signal.signal(signal.SIGUSR1, on_estop)
    signal.signal(signal.SIGUSR2, on_estop)
    rc = svc.run()
    s = svc.summary()
    print(
        "onboard: "
        + " ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in s.items()),
        flush=True,
    )
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
