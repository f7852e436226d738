"""The simulated robot on the bus: the 24 spool modules emulated from the DART simulator.

Each module answers as the hardware would (``docs/bus.md``): STATE (encoder, motor velocity,
status) at 50 Hz, ACCEL and GYRO at 25 Hz, stamped with simulated time. Motors are
velocity-commanded with a first-order response (time constant 50 ms) and the system's rate limit
(the cable moves at most ``rate_m_s``); the encoder is the true spool angle of the cable's actual
rest length through that module's true spool model (layering included). What a module does with
the commanding frames is the firmware's reference behaviour, ``sim.hardware.module_firmware``: only
end-to-end protected commands are taken, a module holds when none valid arrived for 100 ms,
stops its motor when no valid heartbeat arrived for 250 ms, and latches off on ESTOP (per
source).

``bench=True`` emulates the modules on the bench (or with every cable unhooked from its far
end, the calibration wizard's set-up): the spools turn freely, no physics is stepped, the
encoder reads the spool's own angle. ``motor_tau_s`` may differ per module (calibration tests).
``place_on_face`` ends the bench set-up: the cables are hooked back and the robot is put down by
hand on a face (physics from then on); ``call_soon`` runs such a change on the robot's own
thread between two periods.

Lock-step (default): after publishing a period's frames the robot waits for the onboard service's
eight MOTOR_CMD frames before simulating the next 20 ms, so tests run faster than real time and
deterministically. ``realtime=True`` paces simulated time to the wall clock instead.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from onboard.bus import codec
from onboard.constants import CMD_GROUP, N_MODULES, PID_PERIOD_S, Status
from sim.hardware.module_firmware import ModuleFirmware
from sim.physics.episode import Episode

log = logging.getLogger(__name__)

PERIOD_S = PID_PERIOD_S
IMU_EVERY = 2  # periods: 25 Hz
MOTOR_TAU_S = 0.05
STOP_POLL_S = 0.1  # lock-step: how often a wait for commands looks at run()'s stop event
STATUS_MOTOR_ENABLED, STATUS_ESTOP = int(Status.MOTOR_ENABLED), int(Status.ESTOP_LATCHED)
STATUS_HB_LOST, STATUS_REJECTED = int(Status.HEARTBEAT_LOST), int(Status.COMMAND_REJECTED)


def wait_for_heartbeat(bus: Any, timeout_s: float) -> Any:
    """Receive until the onboard service's first HEARTBEAT (the frame) or ``timeout_s`` of wall
    time (None)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = bus.recv(timeout=0.1)
        d = codec.decode(msg) if msg is not None else None
        if isinstance(d, codec.Decoded) and d.kind == "heartbeat":
            return msg
    return None


@dataclass
class RobotOnBus:
    episode: Episode
    bus: Any
    silent: set[int] = field(default_factory=set)  # modules that do not transmit (fault tests)
    command_timeout_s: float = 2.0  # lock-step: wall time to wait for commands
    bench: bool = False  # spools turn freely, no physics (see the module docstring)
    motor_tau_s: np.ndarray | float = MOTOR_TAU_S  # first-order motor time constant(s)
    seed: int = 0  # bench encoder noise

    def __post_init__(self) -> None:
        self.spools = self.episode.spools
        self.rate = self.episode.cfg.system.rate_m_s
        self.omega = np.zeros(N_MODULES)
        self.firmware = ModuleFirmware()
        self.theta = np.zeros(N_MODULES)
        self.period = 0
        self.frames_sent = 0
        self.commands_received = 0
        self.tau = np.broadcast_to(np.asarray(self.motor_tau_s, dtype=np.float64), (N_MODULES,))
        self._rng = np.random.default_rng(self.seed)
        lo, hi = self.episode.cfg.robot.rest_bounds_m
        self.theta_range = (
            self.spools.angle(np.full(N_MODULES, hi)),
            self.spools.angle(np.full(N_MODULES, lo)),
        )

        self._pending: list[tuple[float, Callable[[RobotOnBus], None], threading.Event]] = []
        self._pending_lock = threading.Lock()
        self._stop: Any = None  # run()'s stop event: a lock-step wait ends when it is set
        self.command_gaps = 0  # times the commands stopped for command_timeout_s (logged once)
        self._no_commands = False  # in such a gap now

    @property
    def time_s(self) -> float:
        return self.period * PERIOD_S

    def call_soon(self, fn: Callable[[RobotOnBus], None], delay_s: float = 0.0) -> threading.Event:
        """Run ``fn(self)`` between two periods, the first one at least ``delay_s`` of robot time
        from now (callable from another thread); the event is set when it has run."""
        done = threading.Event()
        with self._pending_lock:
            self._pending.append((self.time_s + delay_s, fn, done))
        return done

    def nudge(self, rad_s: float) -> None:
        """Someone pushes the robot: the whole robot is given an angular velocity of ``rad_s``
        about a horizontal axis through its centre of mass."""
        ph = self.episode.physics
        _, gvel = ph.generalized()
        x, _ = ph.nodes()
        com = x.mean(axis=0)
        omega = np.array([rad_s, 0.0, 0.0])
        rot = ph.bar_rotations()
        g = gvel.reshape(6, 6).copy()
        for k in range(6):  # FreeJoint velocities are in each bar's body frame
            centre = 0.5 * (x[2 * k] + x[2 * k + 1])
            g[k, :3] += rot[k].T @ omega
            g[k, 3:] += rot[k].T @ np.cross(omega, centre - com)
        ph.skeleton.setVelocities(g.reshape(36))  # not set_state: that restarts the clock

    def place_on_face(self, face: int, seed: int = 0) -> None:
        """Hook the cables back at the spools' current lengths and put the robot down on
        ``face`` (settled); physics is stepped from now on."""
        ep = self.episode
        self.bench = False
        ep.reset(seed, face=face, start_rest_m=self.spools.rest_length(self.theta))
        self.theta = self.spools.angle(ep.physics.rest_m)
        self.omega[:] = 0.0

    def start(self, wait_for_master_s: float = 30.0) -> None:
        """Zero the clock and, in lock-step use, wait for the service's first heartbeat."""
        self.theta = self.spools.angle(self.episode.physics.rest_m)
        self.period = 0
        if wait_for_master_s <= 0:
            return
        first = wait_for_heartbeat(self.bus, wait_for_master_s)
        if first is not None:
            self.firmware.take(first, 0.0)  # the run's INIT heartbeat: the modules follow it
        else:
            log.warning(
                "robot: no heartbeat from the onboard service within %.0f s; starting anyway",
                wait_for_master_s,
            )

    def _send_all(self, msgs: list[Any]) -> None:
        """Send a period's frames in order, stamped with simulated time; in one write where the
        bus can (``TcpHubBus.send_many``: one wake-up of the hub instead of one per frame)."""
        for msg in msgs:
            msg.timestamp = self.time_s
        send_many = getattr(self.bus, "send_many", None)
        if send_many is not None:
            send_many(msgs)
        else:
            for msg in msgs:
                self.bus.send(msg)
        self.frames_sent += len(msgs)

    def publish(self) -> None:
        s = self.episode.last
        assert s is not None
        fw = self.firmware
        status = np.full(N_MODULES, 0)
        status[~fw.stopped(self.time_s)] |= STATUS_MOTOR_ENABLED
        if fw.estop:
            status |= STATUS_ESTOP
        if fw.heartbeat_lost(self.time_s):
            status |= STATUS_HB_LOST
        status[fw.take_status()] |= STATUS_REJECTED
        c = self.period & 0xFF
        live = [m for m in range(N_MODULES) if m not in self.silent]
        frames = []
        if self.period % IMU_EVERY == 0:
            accel, gyro = s.sensors.accel_m_s2, s.sensors.gyro_rad_s
            for m in live:
                frames.append(codec.encode_accel(m, accel[m], c))
                frames.append(codec.encode_gyro(m, gyro[m], c))
        if self.bench:
            sigma = self.episode.noise.encoder_sigma_rad
            enc = self.theta + self._rng.normal(scale=sigma, size=N_MODULES)
        else:
            enc = s.sensors.encoder_rad  # true spool angle of the actual rest length, plus noise
        enc_l, omega_l, status_l = enc.tolist(), self.omega.tolist(), status.tolist()
        for m in live:
            frames.append(codec.encode_state(m, enc_l[m], omega_l[m], status_l[m], c))
        self._send_all(frames)

    def take(self, msg: Any) -> bool:
        """Apply one received frame (``sim.hardware.module_firmware``); True for an accepted MOTOR_CMD."""
        return self.firmware.take(msg, self.time_s)

    def receive(self, lockstep: bool) -> None:
        """Lock-step: block until a period's MOTOR_CMD frames arrived, taken by the modules or
        not (or the timeout, or ``run``'s stop event is set); else drain."""
        need = N_MODULES // CMD_GROUP if lockstep else 0
        got = 0
        deadline = time.monotonic() + self.command_timeout_s
        while True:
            wait = max(0.0, deadline - time.monotonic()) if got < need else 0.0
            msg = self.bus.recv(timeout=min(wait, STOP_POLL_S))
            if msg is None:
                if got < need and wait > STOP_POLL_S:
                    if self._stop is not None and self._stop.is_set():
                        return  # stopped while waiting: no commands will come
                    continue
                if got < need and not self._no_commands:  # once a gap, not every period of it
                    self._no_commands = True
                    self.command_gaps += 1
                    log.warning(
                        "robot: no motor commands for %.1f s (t=%.2f s); going on without them "
                        "(said again after they come back and stop again)",
                        self.command_timeout_s,
                        self.time_s,
                    )
                return
            self.take(msg)
            if int(msg.arbitration_id) in codec.MOTOR_CMD_IDS:
                got += 1
                if self._no_commands:
                    self._no_commands = False
                    log.info("robot: motor commands again (t=%.2f s)", self.time_s)

    def advance(self) -> None:
        """Motors and physics over one 20 ms period."""
        stop = self.firmware.stopped(self.time_s)
        target = np.where(stop, 0.0, self.firmware.omega_cmd)
        a = PERIOD_S / (self.tau + PERIOD_S)
        self.omega = np.where(stop, 0.0, self.omega + a * (target - self.omega))
        r_eff = self.spools.rate_m_per_rad(self.theta)
        max_omega = self.rate / r_eff
        self.omega = np.clip(self.omega, -max_omega, max_omega)
        theta_end = self.theta + self.omega * PERIOD_S
        if self.bench:
            self.theta = np.clip(theta_end, *self.theta_range)
            self.period += 1
            return
        ep = self.episode
        lo, hi = ep.cfg.robot.rest_bounds_m
        target_rest = np.clip(self.spools.rest_length(theta_end), lo, hi)
        ep.step(target_rest, physics_steps=round(PERIOD_S / ep.cfg.physics_dt_s))
        self.theta = self.spools.angle(ep.physics.rest_m)  # what the cable actually did
        self.period += 1

    def run(
        self,
        seconds: float,
        lockstep: bool = True,
        realtime: bool = False,
        stop: Any = None,
        wait_for_master_s: float = 30.0,
        before_period: Callable[[RobotOnBus], None] | None = None,
        after_period: Callable[[RobotOnBus], None] | None = None,
    ) -> None:
        """Simulate ``seconds``: each 20 ms period publishes, receives (lock-step: waits for the
        commands) and advances; ``realtime`` paces it to the wall clock. The callbacks run before
        and after every period (fault injection, recording)."""
        self._stop = stop
        self.start(wait_for_master_s)
        t0 = time.monotonic()
        for _ in range(round(seconds / PERIOD_S)):
            if stop is not None and stop.is_set():
                break
            with self._pending_lock:
                due = [p for p in self._pending if p[0] <= self.time_s]
                self._pending = [p for p in self._pending if p[0] > self.time_s]
            for _, fn, done in due:
                fn(self)
                done.set()
            if before_period is not None:
                before_period(self)
            self.publish()
            self.receive(lockstep)
            self.advance()
            if after_period is not None:
                after_period(self)
            if realtime:
                time.sleep(max(0.0, t0 + self.time_s - time.monotonic()))
