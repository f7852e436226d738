"""The onboard service: ``python -m onboard.service --config service.toml`` (console script
``superball-onboard``), started by systemd on the robot (``deploy/superball-onboard.service``).

Every PID tick (50 Hz): wait for the tick's deadline while draining the bus, check health
(watchdog), run the 10 Hz policy step every fifth tick, ramp the commanded rest lengths at the rate
limit, run the spool PIDs and send the motor commands; in safe hold, send hold commands instead.
The tick is read -> update -> write (``onboard.controller``, ``docs/safety.md``): reading the
bus is bounded by the tick's deadline, the update returns commands and a typed status, the write
sends them. The control path never raises: faults become log lines (rate-limited), a safe hold
and telemetry. SIGTERM stops it cleanly within 2 s (motors to hold, logs closed); SIGUSR1 latches
the service's e-stop, SIGUSR2 is the operator's release of every e-stop latch.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from onboard.bundle import Bundle, load_bundle
from onboard.bus.commander import Commander
from onboard.busio import BusIO, RateLimitedLog
from onboard.calibration_file import Calibration, load_calibration
from onboard.clock import BusClock, MonotonicClock
from onboard.config import ServiceConfig
from onboard.constants import Status
from onboard.control import PolicyStep
from onboard.controller import STATE_INIT, Controller, TickInput, TickOutput
from onboard.errors import BundleError, CalibrationFileError
from onboard.features import FILTER_RATE_HZ
from onboard.last_state import read_last_state
from onboard.latency import LatencyRequest
from onboard.process import peak_rss_mib, sd_notify
from onboard.robot.topology import DELTA
from onboard.safety import Bounds, Fault, FaultKind
from onboard.sensing import SensorTable
from onboard.telemetry import TELEMETRY_VERSION, Telemetry, live_server
from onboard.watchdog import Watchdog

log = logging.getLogger("onboard.service")

HEARTBEAT_LOST = int(Status.HEARTBEAT_LOST)
RESYNC_PERIODS = 5  # further behind than this, the scheduler skips ticks rather than bursting
SAVE_STATE_EVERY = 10  # control ticks: the spools' state for the next start's check, 1 Hz


class Service:
    """The onboard service: file loading, the tick loop (read -> update -> write), telemetry."""

    def __init__(self, cfg: ServiceConfig) -> None:
        self.cfg = cfg
        self.period = 1.0 / cfg.control.pid_rate_hz
        self.control_every = round(cfg.control.pid_rate_hz / cfg.control.rate_hz)
        self.table = SensorTable()
        self.clock: BusClock | MonotonicClock = (
            BusClock(period_s=self.period) if cfg.control.clock == "bus" else MonotonicClock()
        )
        bus = cfg.bus
        self.live = live_server(cfg.telemetry.foxglove_port)
        self.telemetry = Telemetry(
            Path(cfg.telemetry.dir),
            cfg.telemetry.bus_log,
            channel=bus.channel if bus.interface == "socketcan" and bus.channel else bus.interface,
            run_info={"config": asdict(cfg)},
            retry_s=cfg.files.retry_s,
            epoch_s=time.time() - self.clock.now(),  # the bus log on the wall clock's epoch
            live=self.live,
        )
        self.io = BusIO(cfg.bus, self.table, self.telemetry.frame, self.clock.stamp, self.clock.now)
        self.commander = Commander()  # this run's nonce and counters (docs/bus.md)
        self.io.nonce = self.commander.nonce
        lim = cfg.limits
        self.bounds = Bounds.for_robot(
            cfg.robot.bar_length_m, lim.rest_min_b, lim.rest_max_b, lim.reading_margin_b
        )
        self.controller = Controller(
            self.bounds,
            self.period,
            rate_m_s=lim.rate_m_s,
            stale_s=lim.stale_s,
            resume_ticks=lim.resume_ticks,
            deadline_miss_periods=lim.deadline_miss_periods,
            heading_rad=math.radians(cfg.control.heading_deg),
            debounce=cfg.control.debounce,
        )
        self.controller.reference = read_last_state(cfg.telemetry.dir)
        self.rl = RateLimitedLog(log)
        self.stop = threading.Event()
        self.local_estop = False
        self._release_pending = False  # SIGUSR2, taken by the next tick
        self._release_announce = False
        self.bundle: Bundle | None = None
        self.calib: Calibration | None = None
        self.file_faults: tuple[Fault, ...] = ()
        self._status = ""  # the last STATUS= told to systemd (``_notify_status``)
        self._next_load = 0.0
        self.last: TickOutput | None = None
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
        self.held_ticks = 0  # control ticks in safe hold (``holds`` counts entries after a run)
        self.overruns = 0  # PID ticks (50 Hz) whose computation took longer than their period
        self.late_ticks = 0  # started more than half a period after their deadline
        self.send_failures = 0
        self._sent_ok = True
        # bounded: the service runs for days; percentiles come from the last 100k ticks
        self.compute_s: deque[float] = deque(maxlen=100_000)
        self.control_compute_s: deque[float] = deque(maxlen=20_000)
        self.control_cpu_s: deque[float] = deque(maxlen=20_000)  # CPU time of the same ticks
        self.section_s = {"send": 0.0, "report": 0.0}  # the controller times the rest
        self.skipped_ticks = 0
        self.telemetry_closed = True
        self._load_files()

    @property
    def watchdog(self) -> Watchdog:
        return self.controller.watchdog

    @property
    def policy(self) -> PolicyStep | None:
        return self.controller.policy

    # --- files ---------------------------------------------------------------------------------

    def _load_files(self) -> None:
        """Load what is missing; any failure is a file fault (hold) and is retried every
        ``files.retry_s``, never an exception on the control path."""
        faults = []
        if self.calib is None:
            try:
                calib = load_calibration(self.cfg.files.calibration or None)
                self.controller.set_calibration(calib)
                self.calib = calib
                log.info("calibration: loaded %s", calib.source)
            except Exception as err:  # CalibrationFileError, or anything a bad file provokes
                why = str(err) if isinstance(err, CalibrationFileError) else _describe(err)
                faults.append(Fault(FaultKind.CALIBRATION, detail=why))
                self.rl.error("calibration", "calibration: %s; holding until it is fixed", why)
        if self.bundle is None:
            try:
                bundle = load_bundle(self.cfg.files.bundle, self.cfg.robot.bar_length_m)
                self.controller.set_bundle(bundle)
                self.bundle = bundle
                log.info(
                    "bundle: loaded %s (%s)",
                    self.cfg.files.bundle,
                    bundle.info.controller,
                )
            except Exception as err:  # BundleError, or anything a bad file provokes
                why = str(err) if isinstance(err, BundleError) else _describe(err)
                faults.append(Fault(FaultKind.BUNDLE, detail=why))
                self.rl.error("bundle", "bundle: %s; holding until it is fixed", why)
        self.file_faults = tuple(faults)
        self._next_load = time.monotonic() + self.cfg.files.retry_s
        self._notify_status()

    def _notify_status(self) -> None:
        """``STATUS=`` for ``systemctl status`` when it changes: why the service holds while a
        file is missing or corrupt (the process runs, so systemd alone shows it active), and
        ``running`` once every file loaded."""
        status = (
            "holding: " + "; ".join(f"{f.kind.value}: {f.detail}" for f in self.file_faults)
            if self.file_faults
            else f"running {self.cfg.files.bundle}"
        )
        status = " ".join(status.split())  # one line
        if status != self._status:
            sd_notify(f"STATUS={status}")
            self._status = status

    # --- operator ------------------------------------------------------------------------------

    def latch_estop(self) -> None:
        """SIGUSR1: the service's own e-stop (hold, and ESTOP on the bus until released)."""
        self.local_estop = True
        log.warning("e-stop latched (local)")

    def operator_release(self) -> None:
        """SIGUSR2: the operator's release of every e-stop latch — the service's own, the
        foreign-command latch and every bus node's — sent to the modules as ``release_all``."""
        self.local_estop = False
        self._release_pending = True
        log.warning("e-stop: operator release of every latch")

    # --- one PID tick: read (done by the clock's wait) -> update -> write ------------------------

    def tick(self, t: float) -> None:
        start = time.perf_counter()
        start_cpu = time.thread_time()
        if self.file_faults and time.monotonic() >= self._next_load:
            self._load_files()
        control = self.ticks % self.control_every == 0
        release = self._release_pending
        if release:
            self._release_pending = False
            refusal = self.controller.release_refusal(t)
            if refusal is not None:
                log.error("e-stop: operator release refused: %s", refusal)
                release = False
            else:
                self.io.release_estops()
                self._release_announce = True
        report = []
        why = self.telemetry.fault()
        if why:
            report.append(Fault(FaultKind.TELEMETRY, detail=why))
        if not self._sent_ok:
            report.append(Fault(FaultKind.BUS, detail=self.io.last_error))
        late = self.clock.now() - t if isinstance(self.clock, MonotonicClock) else 0.0
        if late > 0.5 * self.period:
            self.late_ticks += 1
        out = self.controller.update(
            TickInput(
                t=t,
                control=control,
                late_s=late,
                file_faults=self.file_faults,
                report_faults=tuple(report),
                local_estop=self.local_estop,
                operator_release=release,
            ),
            self.table,
        )
        self.last = out
        holding = [f for f in out.faults if f.holds]
        if holding:
            self.rl.warning(
                "faults:" + ",".join(f.kind.value for f in holding),
                "safe hold: %s",
                "; ".join(str(f) + (f" ({f.detail})" if f.detail else "") for f in holding),
            )
        t_write = time.perf_counter()
        self._sent_ok = self.io.send(
            self.commander.motor_cmds(out.velocity_rad_s, np.full(24, out.hold), self.ticks), t
        )
        if not self._sent_ok:
            self.send_failures += 1
            self.rl.warning("send", "bus: commands not sent")
        t_send = time.perf_counter()
        if control:
            state = STATE_INIT if self._announcing() else out.state
            self.io.send([self.commander.heartbeat(state, len(out.faults))], t)
            if out.estop:  # repeated at 10 Hz while latched
                self.io.send([self.commander.estop(True)], t)
            elif self._release_announce:  # the operator's release, told to the modules once
                self.io.send([self.commander.estop(False, release_all=True)], t)
                self._release_announce = False
            self._telemetry(t, out, late)
            self.held_ticks += bool(out.hold)
            if self.control_ticks % SAVE_STATE_EVERY == 0:
                spools = self.controller.state_to_save(self.table, out.measured_m)
                if spools is not None:
                    self.telemetry.save_state(spools.to_json())
            self.control_ticks += 1
            sd_notify("WATCHDOG=1")
        self.telemetry.flush()
        self.ticks += 1
        spent = time.perf_counter() - start
        self.compute_s.append(spent)
        if control:
            self.control_compute_s.append(spent)
            self.control_cpu_s.append(time.thread_time() - start_cpu)
            self.section_s["send"] += t_send - t_write
            self.section_s["report"] += start + spent - t_send
        if spent > self.period:
            self.overruns += 1

    def _telemetry(self, t: float, out: TickOutput, late_s: float) -> None:
        r = self.controller.last_result
        tel = self.telemetry
        rec: dict[str, Any] = {
            "v": TELEMETRY_VERSION,
            "t": round(t, 4),
            "tick": self.control_ticks,
            "hold": out.hold,
            "state": out.state,
            "late_ms": round(1000 * late_s, 2),
            "faults": [str(f) for f in out.faults],
            "fault_detail": {str(f): f.detail for f in out.faults if f.detail},
            "overruns": self.overruns,
            "late_ticks": self.late_ticks,
            "bad_frames": self.io.bad_frames,
            "rejected_values": self.io.rejected_values,
            "foreign_frames": self.table.foreign_frames,
            "send_errors": self.io.send_errors,
            "telemetry_dropped": tel.dropped_records + tel.dropped_frames,
            # every key on every tick (docs/telemetry.schema.json): null where nothing is known
            "mu_raw": None if r is None else r.raw_face,
            "mu": None if r is None else r.face,
            "j": None,
            "face_type": None,
            "reflect": None,
            # summarised by the writer thread (obs_summary)
            "obs": None if r is None else r.observation,
            "edge_crossings": None,
            "stall_kicks": None,
            # the arrays are handed over, not copied: the controller only ever rebinds these to
            # new arrays (clip, setpoint + step, a new result), never writes into them
            "setpoint_m": out.setpoint_m,
            "targets_m": out.targets_m,
            "measured_m": out.measured_m,
        }
        if r is not None and r.remap is not None:
            rec["j"] = r.remap.j
            rec["face_type"] = "delta" if r.remap.face_type == DELTA else "lambda"
            rec["reflect"] = r.remap.reflect
        policy = self.controller.policy
        if policy is not None and policy.tracker is not None:
            rec["edge_crossings"] = policy.tracker.crossings
        if policy is not None and policy.stall is not None:
            rec["stall_kicks"] = policy.stall.kicks
        tel.line(rec)

    # --- loop ------------------------------------------------------------------------------------

    def _announcing(self) -> bool:
        """Whether the heartbeat says INIT: the run's first heartbeat, and while no module has
        reported yet or any reports that it does not follow this run (one that restarted: the
        modules follow a run only from an INIT heartbeat, ``onboard.bus.commander``)."""
        if self.commander.heartbeats == 0 or not np.isfinite(self.table.state_time).any():
            return True
        return self.table.reports(HEARTBEAT_LOST)

    def _announce(self) -> None:
        """Lock-step: send INIT heartbeats until the modules start talking (they wait for one)."""
        next_hb = 0.0
        while not self.stop.is_set() and not np.isfinite(self.table.state_time).any():
            if time.monotonic() >= next_hb:
                self.io.send([self.commander.announce()], 0.0)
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
            self.io.send(
                self.commander.motor_cmds(np.zeros(24), np.ones(24, bool), self.ticks),
                self.clock.now(),
            )
            self.io.close()
            self.telemetry_closed = self.telemetry.close(timeout_s=1.0)
            if self.live is not None:
                self.live.close()
            self.latency.release()
        return 0

    def summary(self) -> dict[str, float]:
        def pct(values: deque[float], q: float) -> float:
            x = sorted(values) or [0.0]
            return 1000 * x[min(len(x) - 1, int(q * (len(x) - 1)))]

        sec = self.controller.sections
        n = max(1, self.control_ticks)
        return {
            "ticks": self.ticks,
            "control_ticks": self.control_ticks,
            "overruns": self.overruns,
            "late_ticks": self.late_ticks,
            "skipped_ticks": self.skipped_ticks,
            "holds": self.watchdog.hold_events,
            "held_ticks": self.held_ticks,
            "bad_frames": self.io.bad_frames,
            "foreign_frames": self.table.foreign_frames,
            "frames_in": self.io.frames_in,
            "frames_out": self.io.frames_out,
            "rejected_values": self.io.rejected_values,
            "saturated_values": self.io.saturated_values,
            "bus_log_dropped": self.telemetry.dropped_frames,
            "telemetry_faults": self.telemetry.faults,
            "pid_tick_p50_ms": pct(self.compute_s, 0.5),
            "pid_tick_p99_ms": pct(self.compute_s, 0.99),
            "control_tick_p50_ms": pct(self.control_compute_s, 0.5),
            "control_tick_p99_ms": pct(self.control_compute_s, 0.99),
            "control_tick_cpu_p50_ms": pct(self.control_cpu_s, 0.5),
            "control_tick_cpu_p99_ms": pct(self.control_cpu_s, 0.99),
            "peak_rss_mib": peak_rss_mib(),
            "cpu_dma_latency_us": self.latency.us if self.latency.held else -1,
            **self._stage_means(),
            "section_checks_ms": 1000 * sec.checks / n,
            "section_policy_ms": 1000 * sec.policy / n,
            "section_pid_ms": 1000 * sec.pid / n,
            **{f"section_{k}_ms": 1000 * v / n for k, v in self.section_s.items()},
        }

    def _stage_means(self) -> dict[str, float]:
        """Mean wall time of each policy-step stage, ms (classify, select, observe, policy)."""
        p = self.controller.policy
        if p is None or p.stage_n == 0:
            return {}
        return {f"stage_{k}_ms": 1000 * v / p.stage_n for k, v in p.stage_s.items()}


def _describe(err: BaseException) -> str:
    return f"unexpected {type(err).__name__}: {err}"[:500]


if __name__ == "__main__":
    from onboard.daemon import main

    raise SystemExit(main())
