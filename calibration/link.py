"""The wizard's connection to the modules: the onboard service's bus I/O, DBC and clock, and a
50 Hz loop in a background thread that always sends the modules a heartbeat and motor commands
(hold, unless a motion is running), so the robot stays safe while the wizard waits for the
technician.

A motion is a function ``f(t, table) -> (velocity [24], hold [24])`` run by the loop until it
returns ``None``; ``run`` starts one and blocks until it ends.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from calibration.errors import LinkError
from onboard.bus.commander import Commander
from onboard.busio import BusIO
from onboard.clock import BusClock, MonotonicClock
from onboard.config import ServiceConfig
from onboard.constants import PID_PERIOD_S, HeartbeatState, Status
from onboard.sensing import SensorTable

PERIOD_S = PID_PERIOD_S
STATE_INIT, STATE_RUN = int(HeartbeatState.INIT), int(HeartbeatState.RUN)
STATE_HOLD = int(HeartbeatState.HOLD)
HEARTBEAT_LOST = int(Status.HEARTBEAT_LOST)

Motion = Callable[[float, SensorTable], tuple[np.ndarray, np.ndarray] | None]


class RobotLink:
    def __init__(self, cfg: ServiceConfig) -> None:
        self.table = SensorTable()
        self.clock: BusClock | MonotonicClock = (
            BusClock(PERIOD_S) if cfg.control.clock == "bus" else MonotonicClock()
        )
        self.io = BusIO(cfg.bus, self.table, None, self.clock.stamp)
        self.commander = Commander()  # the wizard's own run: nonce and counters
        self.io.nonce = self.commander.nonce
        self.stop = threading.Event()
        self._motion: Motion | None = None
        self._done = threading.Event()
        self._error: BaseException | None = None
        self._lock = threading.Lock()
        self.ticks = 0
        self._thread = threading.Thread(target=self._loop, name="calibration-bus", daemon=True)

    def start(self) -> RobotLink:
        if not self.io.ensure_open():
            raise LinkError(f"cannot open the bus: {self.io.last_error}")
        # announce ourselves: a lock-step robot waits for a heartbeat before its first frames,
        # and the modules follow a run from its INIT heartbeat (onboard.bus.commander)
        self.io.send([self.commander.announce()], 0.0)
        self._thread.start()
        return self

    def close(self) -> None:
        self.stop.set()
        self._thread.join(timeout=10)
        self.io.close()

    @property
    def now(self) -> float:
        return self.clock.now()

    def _loop(self) -> None:
        t = -PERIOD_S  # the first period is t = 0 (the robot's first frames)
        hold = np.ones(24, dtype=bool)
        while not self.stop.is_set():
            t += PERIOD_S
            self.clock.wait_until(t, self.io, self.stop)
            vel, hold_now, state = np.zeros(24), hold, STATE_HOLD
            with self._lock:
                motion = self._motion
            if motion is not None:
                try:
                    out = motion(t, self.table)
                except BaseException as err:  # a bug in a step must not leave motors running
                    out, self._error = None, err
                if out is None:
                    with self._lock:
                        self._motion = None
                    self._done.set()
                else:
                    vel, hold_now = out
                    state = STATE_RUN
            if self.table.reports(HEARTBEAT_LOST):
                state = STATE_INIT  # a module that does not follow this run joins it again
            frames = self.commander.motor_cmds(vel, hold_now, self.ticks)
            frames.append(self.commander.heartbeat(state, 0))
            self.io.send(frames, t)
            self.ticks += 1

    def run(self, motion: Motion, timeout_s: float = 600.0) -> None:
        """Run ``motion`` on the loop until it returns None; raises what it raised."""
        self._done.clear()
        self._error = None
        with self._lock:
            self._motion = motion
        # in slices: a Ctrl-C taken by another thread is handled at the next slice
        end = time.monotonic() + timeout_s
        while not self._done.wait(0.2) and time.monotonic() < end:
            pass
        if not self._done.is_set():
            with self._lock:
                self._motion = None
            raise LinkError(f"motion did not finish within {timeout_s:.0f} s (wall clock)")
        if self._error is not None:
            raise self._error

    def wait(self, seconds: float) -> None:
        """Hold everything for ``seconds`` of robot time (frames keep arriving)."""
        end: list[float] = []

        def idle(t: float, _: SensorTable) -> Any:
            if not end:
                end.append(t + seconds)
            return None if t >= end[0] else (np.zeros(24), np.ones(24, dtype=bool))

        self.run(idle)

    def record(self, seconds: float) -> tuple[np.ndarray, np.ndarray]:
        """Hold everything for ``seconds`` of robot time and keep every complete IMU sample:
        accelerometer ``[n, 24, 3]`` and gyro ``[n, 24, 3]``, one row each time all 24 modules
        have sent a newer pair of frames than the last row's."""
        accel: list[np.ndarray] = []
        gyro: list[np.ndarray] = []
        end: list[float] = []
        last = [-np.inf]

        def motion(t: float, table: SensorTable) -> Any:
            if not end:
                end.append(t + seconds)
                last[0] = t  # nothing received before the recording started
            fresh = min(float(table.accel_time.min()), float(table.gyro_time.min()))
            if fresh > last[0]:
                last[0] = float(max(table.accel_time.max(), table.gyro_time.max()))
                accel.append(table.accel.copy())
                gyro.append(table.gyro.copy())
            return None if t >= end[0] else (np.zeros(24), np.ones(24, dtype=bool))

        self.run(motion)
        return np.array(accel).reshape(-1, 24, 3), np.array(gyro).reshape(-1, 24, 3)

    # --- motions used by the steps ----------------------------------------------------------

    def move_to(
        self,
        theta_target: np.ndarray,
        speed_rad_s: float = 8.0,
        tolerance_rad: float = 0.05,
        timeout_s: float = 60.0,
        settle_s: float = 0.3,
    ) -> np.ndarray:
        """Drive the spools to encoder angles (NaN: leave that spool held) with a proportional
        loop on the encoder at most ``speed_rad_s``; returns the angles reached."""
        target = np.asarray(theta_target, dtype=np.float64)
        active = np.isfinite(target)
        start: list[float] = []
        settled: list[float] = []

        def motion(t: float, table: SensorTable) -> Any:
            if not start:
                start.append(t)
            err = np.where(active, target - table.encoder_rad, 0.0)
            if np.all(np.abs(err[active]) < tolerance_rad):
                if not settled:
                    settled.append(t)
                if t - settled[0] >= settle_s:
                    return None
            if t - start[0] > timeout_s:
                raise LinkError(
                    "spools did not reach their targets: modules "
                    + ", ".join(str(m) for m in np.flatnonzero(np.abs(err) >= tolerance_rad))
                )
            vel = np.clip(4.0 * err, -speed_rad_s, speed_rad_s)
            return vel, ~active

        self.run(motion)
        return self.table.encoder_rad.copy()

    def step_test(
        self, modules: np.ndarray, velocity_rad_s: float, seconds: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Command ``velocity`` to the given spools (bool ``[24]``) from rest for ``seconds``,
        then stop; returns the commanded and the reported motor velocities, one row per period
        ``[n, 24]`` each."""
        cmd: list[np.ndarray] = []
        meas: list[np.ndarray] = []
        start: list[float] = []

        def motion(t: float, table: SensorTable) -> Any:
            if not start:
                start.append(t)
            k = len(cmd)
            meas.append(table.motor_vel_rad_s.copy())
            if t - start[0] >= seconds:
                return None
            u = np.where(modules, velocity_rad_s if k > 0 else 0.0, 0.0)
            cmd.append(u)
            return u, ~modules

        self.run(motion)
        n = min(len(cmd), len(meas))
        return np.array(cmd[:n]), np.array(meas[:n])

    def track(
        self,
        theta_of_t: Callable[[float], np.ndarray],
        seconds: float,
        pid: Any,
        active: np.ndarray,
    ) -> np.ndarray:
        """Follow ``theta_of_t(time since start)`` with ``pid`` (``onboard.pid.SpoolPid``) on the
        ``active`` spools; returns the angle errors ``[n, 24]`` sampled each period."""
        errors: list[np.ndarray] = []
        start: list[float] = []
        pid.reset()

        def motion(t: float, table: SensorTable) -> Any:
            if not start:
                start.append(t)
            s = t - start[0]
            if s >= seconds:
                return None
            target = theta_of_t(s)
            errors.append(np.where(active, target - table.encoder_rad, 0.0))
            vel = pid.update(target, table.encoder_rad, PERIOD_S)
            return np.where(active, vel, 0.0), ~active

        self.run(motion)
        return np.array(errors)
