"""One PID tick's update: sensor state and tick inputs in, motor commands and a typed status out.

The service's tick is read -> update -> write (``docs/safety.md``): ``onboard.busio`` reads the
bus into a ``SensorTable`` (bounded by the tick's deadline), ``Controller.update`` computes this
tick's commands, and the service sends them. ``update`` does no I/O and reads no clock: what it
returns depends only on its inputs and the controller's own state (PID integrals, setpoint, the
policy step's debouncer and heading, the watchdog, the foreign-command latch), so safe hold, the
bounds and the fault handling are tested without a bus or a simulator. It never raises: an
unexpected error becomes an ``INTERNAL`` fault and a hold.

Guarantees (tested in ``tests/safety``): every rest-length setpoint and target lies in
[``bounds.lo_m``, ``bounds.hi_m``]; a measured rest length outside the physical range is an
invalid reading (hold), never a setpoint; no velocity command moves a cable further past a bound;
velocities are finite and within each spool's limit; in hold every motor is told to hold.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from onboard.bundle import Bundle
from onboard.calibration_file import Calibration
from onboard.constants import N_MODULES, HeartbeatState, Status
from onboard.control import ControlResult, PolicyStep
from onboard.last_state import LastState, changed_spools, describe
from onboard.pid import SpoolPid
from onboard.safety import Bounds, Fault, FaultKind, modules_where
from onboard.sensing import Fusion, SensorTable
from onboard.watchdog import Watchdog, sensors_ok

log = logging.getLogger(__name__)

STATE_INIT, STATE_RUN, STATE_HOLD, STATE_ESTOP = (int(s) for s in HeartbeatState)  # docs/bus.md
N = N_MODULES  # cables, one module each
FOREIGN_QUIET_S = 1.0  # a foreign commander must have been quiet this long for a release
DISABLED_TICKS = 3  # run ticks before a module's "motor off" status means it is not following
ESTOP_LATCHED, MOTOR_ENABLED = int(Status.ESTOP_LATCHED), int(Status.MOTOR_ENABLED)
NONE = np.zeros(N, dtype=bool)
NONE.setflags(write=False)


@dataclass(frozen=True)
class TickInput:
    """What the service knows about this tick besides the sensor table."""

    t: float  # the tick's time, s (the clock's time base)
    control: bool  # a 10 Hz control tick (the policy runs)
    late_s: float = 0.0  # how late the tick started (monotonic clock; 0 in lock-step)
    file_faults: tuple[Fault, ...] = ()  # bundle / calibration loading
    report_faults: tuple[Fault, ...] = ()  # telemetry, bus sends (never hold)
    local_estop: bool = False  # SIGUSR1
    operator_release: bool = False  # SIGUSR2: clears the foreign-command latch


@dataclass(frozen=True, eq=False)
class TickOutput:
    velocity_rad_s: np.ndarray  # [24], zeros where hold
    hold: bool  # every motor told to hold
    faults: tuple[Fault, ...]
    state: int  # heartbeat state
    estop: bool  # the service asserts an e-stop on the bus (local or foreign-command latch)
    setpoint_m: np.ndarray | None  # [24] the commanded rest lengths, within the bounds
    targets_m: np.ndarray | None  # [24] the policy's targets, within the bounds
    measured_m: np.ndarray | None  # [24] rest lengths from the encoders
    result: ControlResult | None  # the policy step's diagnostics (control ticks)


@dataclass
class Sections:
    """Wall time of the parts of the control ticks, summed (the benchmark prints the means)."""

    checks: float = 0.0
    policy: float = 0.0
    pid: float = 0.0
    n: int = 0
    last: dict[str, float] = field(default_factory=dict)


class Controller:
    def __init__(
        self,
        bounds: Bounds,
        period_s: float,
        *,
        rate_m_s: float,
        stale_s: float,
        resume_ticks: int,
        deadline_miss_periods: float,
        heading_rad: float,
        debounce: int,
    ) -> None:
        self.bounds = bounds
        self.period = period_s
        self.rate_m_s = rate_m_s
        self.deadline_s = deadline_miss_periods * period_s
        self.heading_rad = heading_rad
        self.debounce = debounce
        self.watchdog = Watchdog(stale_s, resume_ticks)
        self.calib: Calibration | None = None
        self.fusion: Fusion | None = None
        self.pid: SpoolPid | None = None
        self.policy: PolicyStep | None = None
        self.setpoint_m: np.ndarray | None = None
        self.targets_m: np.ndarray | None = None
        self.last_result: ControlResult | None = None
        self.foreign_seen = 0  # the table's foreign-frame count already acted on
        self.foreign_latched = False
        self.foreign_last_t = -np.inf  # when the last foreign frame was seen (tick time)
        self.run_ticks = 0  # consecutive ticks the service commanded the motors to run
        self.reference: LastState | None = None  # the last run's spools (onboard.last_state)
        self.reference_checked = False
        self.calibration_changed: dict[int, float] = {}  # latched until the operator accepts
        self.sections = Sections()

    # --- configuration (files loaded by the service) ---------------------------------------------

    def set_calibration(self, calib: Calibration) -> None:
        self.calib = calib
        self.reference_checked = False  # check this calibration against the last run
        self.fusion = Fusion(calib.spools, calib.imu_rotation)
        self.pid = SpoolPid(**calib.pid_arrays())

    def set_bundle(self, bundle: Bundle) -> None:
        self.policy = PolicyStep(
            bundle, self.heading_rad, self.debounce, (self.bounds.lo_m, self.bounds.hi_m)
        )

    # --- the update ------------------------------------------------------------------------------

    def update(self, inp: TickInput, table: SensorTable) -> TickOutput:
        """This tick's commands and status (never raises)."""
        try:
            return self._update(inp, table)
        except Exception as err:  # a bug must not take the robot with it
            log.exception("controller: unexpected error; holding")
            fault = Fault(FaultKind.INTERNAL, detail=f"{type(err).__name__}: {err}")
            self.watchdog.update([fault])
            self._enter_hold(None, reset_policy=True)
            return TickOutput(
                np.zeros(N), True, (fault,), STATE_HOLD, self.foreign_latched, None, None,
                None, None,
            )  # fmt: skip

    def release_refusal(self, t: float) -> str | None:
        """Why the operator's release must be refused now (None: it may go ahead): a foreign
        commander that is still sending holds the robot until it has been quiet for
        ``FOREIGN_QUIET_S``."""
        ago = t - self.foreign_last_t
        if self.foreign_latched and ago < FOREIGN_QUIET_S:
            return (
                f"a foreign commander is still on the bus (its last frame {ago:.1f} s ago); "
                f"the robot stays held until it has been quiet for {FOREIGN_QUIET_S:.0f} s "
                "and the operator releases again"
            )
        return None

    def _update(self, inp: TickInput, table: SensorTable) -> TickOutput:
        t0 = time.perf_counter()
        faults, measured = self._checks(inp, table)
        t1 = time.perf_counter()
        ok = sensors_ok(faults)
        if self.fusion is not None:
            if ok:
                self.fusion.track(table, self.period)
            else:  # start again from the accelerometers when the data is healthy again
                self.fusion.gravity.reset()
        result = None
        if inp.control and ok and self.policy is not None and self.fusion is not None:
            result = self.policy.step(self.fusion.fuse(table, measured))
            self.last_result = result
            if result.fault:
                faults.append(Fault(FaultKind.POLICY, detail=result.fault))
            elif result.targets_m is not None:
                self.targets_m = self.bounds.clip(result.targets_m)
        t2 = time.perf_counter()
        faults += inp.report_faults
        hold = self.watchdog.update(faults)
        if hold or measured is None or self.pid is None or self.calib is None:
            self._enter_hold(measured, reset_policy=any(f.holds for f in faults))
            velocity = np.zeros(N)
            hold = True
        else:
            velocity = self._run(table, measured, self.pid, self.calib)
        self.run_ticks = 0 if hold else self.run_ticks + 1
        estop = inp.local_estop or self.foreign_latched
        stopped = estop or bool(table.estop_sources) or table.reports(ESTOP_LATCHED)
        state = STATE_ESTOP if stopped else STATE_HOLD if hold else STATE_RUN
        t3 = time.perf_counter()
        if inp.control:
            s = self.sections
            s.checks += t1 - t0
            s.policy += t2 - t1
            s.pid += t3 - t2
            s.n += 1
        return TickOutput(
            velocity, hold, tuple(faults), state, estop, self.setpoint_m, self.targets_m,
            measured, result,
        )  # fmt: skip

    def _checks(self, inp: TickInput, table: SensorTable) -> tuple[list[Fault], np.ndarray | None]:
        """This tick's faults from the files, the sensors, the modules, the bus and the clock,
        and the measured rest lengths (None without a calibration)."""
        if table.foreign_frames > self.foreign_seen:
            self.foreign_seen = table.foreign_frames
            self.foreign_latched = True
            self.foreign_last_t = inp.t
        if inp.operator_release and self.release_refusal(inp.t) is None:
            self.foreign_latched = False
            self.calibration_changed = {}  # the operator accepts the new calibration
        faults = list(inp.file_faults)
        faults += self.watchdog.sensor_faults(table, inp.t)
        disabled = self._disabled(table, inp.t)
        if disabled.any():
            faults.append(
                Fault(
                    FaultKind.MODULE_DISABLED,
                    modules_where(disabled),
                    "motor off while commanded to run (the module is not taking our commands)",
                )
            )
        if inp.local_estop:
            faults.append(Fault(FaultKind.ESTOP_LOCAL))
        if self.foreign_latched:
            ids = ",".join(f"0x{i:03X}" for i in sorted(table.foreign_ids))
            faults.append(Fault(FaultKind.FOREIGN_COMMAND, detail=f"frames on {ids}"))
        if inp.late_s > self.deadline_s:
            faults.append(Fault(FaultKind.DEADLINE, detail=f"{1000 * inp.late_s:.0f} ms late"))
        measured = None
        if self.calib is not None:
            measured = self.calib.spools.rest_length(table.encoder_rad)
            impossible = self.bounds.implausible(measured)
            if impossible.any():
                faults.append(
                    Fault(
                        FaultKind.INVALID,
                        modules_where(impossible),
                        "measured rest length outside the physical range",
                    )
                )
        if measured is not None and self.calib is not None:
            self._check_reference(table, measured, faults)
        if self.calibration_changed:
            faults.append(
                Fault(
                    FaultKind.CALIBRATION_CHANGED,
                    tuple(sorted(self.calibration_changed)),
                    describe(self.calibration_changed, self.calib.source if self.calib else ""),
                )
            )
        return faults, measured

    def _run(
        self, table: SensorTable, measured: np.ndarray, pid: SpoolPid, calib: Calibration
    ) -> np.ndarray:
        """Running: the setpoint slews toward the targets at the rate limit, within the bounds,
        and the spool PID drives the motors toward it (guarded by the bounds)."""
        if self.setpoint_m is None:
            self.setpoint_m = self.bounds.clip(measured)
        if self.targets_m is not None:
            step = self.rate_m_s * self.period
            self.setpoint_m = self.setpoint_m + np.clip(
                self.targets_m - self.setpoint_m, -step, step
            )
        self.setpoint_m = self.bounds.clip(self.setpoint_m)
        theta_target = calib.spools.angle(self.setpoint_m)
        velocity = pid.update(theta_target, table.encoder_rad, self.period)
        return self.bounds.guard(np.where(np.isfinite(velocity), velocity, 0.0), measured)

    def _check_reference(
        self, table: SensorTable, measured: np.ndarray, faults: list[Fault]
    ) -> None:
        """Once per calibration, with every module's data fresh and valid: the spools that did
        not turn since the last run must give the same rest lengths (``onboard.last_state``)."""
        if self.reference_checked or not sensors_ok(faults):
            return
        self.reference_checked = True
        if self.reference is not None:
            self.calibration_changed = changed_spools(self.reference, table.encoder_rad, measured)

    def state_to_save(self, table: SensorTable, measured: np.ndarray | None) -> LastState | None:
        """What to keep for the next run's check: None until this calibration was checked (and,
        if it changed resting cables, accepted), so a restart never accepts it silently."""
        if measured is None or self.calib is None or not self.reference_checked:
            return None
        if self.calibration_changed or self.bounds.implausible(measured).any():
            return None
        return LastState(table.encoder_rad.copy(), measured.copy(), self.calib.source)

    def _disabled(self, table: SensorTable, t: float) -> np.ndarray:
        """``[24]`` bool: fresh modules reporting their motor off although the service has
        commanded them to run for ``DISABLED_TICKS`` ticks (their status lags a period)."""
        if (
            self.run_ticks < DISABLED_TICKS
            or int(np.bitwise_and.reduce(table.status)) & MOTOR_ENABLED
        ):
            return NONE  # (the common case: every module reports its motor on)
        fresh = t - table.state_time <= self.watchdog.stale_s
        return fresh & ((table.status & MOTOR_ENABLED) == 0)

    def _enter_hold(self, measured: np.ndarray | None, reset_policy: bool) -> None:
        """Safe hold: the setpoint follows the measured lengths (within the bounds; invalid
        readings keep the last setpoint), the targets are dropped, the PID starts again."""
        if measured is not None:
            bad = self.bounds.implausible(measured)
            base = self.setpoint_m if self.setpoint_m is not None else self.bounds.clip(measured)
            self.setpoint_m = np.where(bad, base, self.bounds.clip(measured))
        self.targets_m = None
        if self.pid is not None:
            self.pid.reset()
        if self.policy is not None and reset_policy:
            self.policy.reset()
