"""Applies a ``sim.physics.perturb.Perturbation`` to an ``Episode``'s world, sensors and actuation.

Built by ``Episode`` only for a perturbation that is on, so an unperturbed episode runs exactly the
code it ran before. Everything is set per reset on the live world (no rebuild: the cable
parameters are the kernel's parameter vector, masses, inertias and friction coefficients are set
on the DART bodies and shapes), with absolute values from the ``SimConfig`` times a factor, so a
reset never compounds the last one. The draws come from ``(reset seed, perturbation)`` streams of
their own: the episode's own random stream (start state, waypoints, sensor noise) is the
unperturbed episode's, and turning one perturbation on does not change another's draws.

Actuation, in the order a command takes on the robot: the control tick's command frame (lost or
late: ``can_drop``), the true spools (the service winds its target through the model it assumes:
``spool``), the PID and motor lag (``motor``), then the kernel's rate limit as before. The motor
is the service's P loop with the motor's lag lumped into its time constant tau: every 5 ms slice
the kernel is given ``rest + (1 - exp(-slice / tau)) (command - rest)`` as its goal, so a small
error decays as exp(-t / tau) from where the cable actually is (stalled or not) and a large one
moves at the rate limit. A command
frame is the first ``Episode.step`` of each control period (``SimConfig.substeps`` physics steps
since the reset), so a controller that runs its sensor periods as several ``step`` calls with the
same target (``toolchain.evaluate.run_trial``) sends one frame per tick, and a target that repeats
the last one still arrives again; a changed target within a period is a frame too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from onboard.spool import SpoolParams
from sim.physics import kernel
from sim.physics import perturb as pt
from sim.physics.errors import ConfigError
from sim.physics.params import SimConfig
from sim.physics.sensors import SensorModel, mount_errors
from sim.physics.world import Physics

_STREAM = 0x6A9  # the perturbations' seed-sequence tag: draws never share the episode's stream
LAG_CHUNK_S = 0.005  # the motor lag is advanced in 5 ms slices


def _factor(rng: np.random.Generator, frac: float, n: int | None = None, floor: float = 0.0) -> Any:
    """``1 + U(-frac, frac)`` (``n`` of them, or one), at least ``floor``."""
    return np.maximum(1.0 + rng.uniform(-frac, frac, n), floor)


class RealityGap:
    """The perturbed parts of one episode (module docstring)."""

    def __init__(
        self,
        p: pt.Perturbation,
        cfg: SimConfig,
        physics: Physics,
        sensors: SensorModel,
        spools: SpoolParams,
    ) -> None:
        self.p, self.cfg, self.physics, self.sensors = p, cfg, physics, sensors
        self.assumed = spools  # the spool model the service assumes (the Episode's spools)
        self.true_spools = spools
        if p.sensor_noise:
            g = 1.0 + pt.NOISE_GAIN * p.sensor_noise
            n = sensors.noise
            sensors.noise = replace(
                n,
                encoder_sigma_rad=g * n.encoder_sigma_rad,
                accel_sigma_m_s2=g * n.accel_sigma_m_s2,
                gyro_sigma_rad_s=g * n.gyro_sigma_rad_s,
            )
        self._mount0 = sensors.mount.copy()
        sk = physics.skeleton
        self._bars = [sk.getBodyNode(k) for k in range(6)]
        ground = physics.world.getSkeleton("ground").getBodyNode(0)
        self._surfaces = [
            body.getShapeNode(i).getDynamicsAspect()
            for body in (*self._bars, ground)
            for i in range(body.getNumShapeNodes())
            if body.getShapeNode(i).hasDynamicsAspect()
        ]
        self.tau_s: np.ndarray | None = None  # per-spool lag time constant (motor)
        self._can: np.random.Generator | None = None
        self._late_steps = max(1, round(pt.CAN_LATE_S / cfg.physics_dt_s))
        self._seed = 0  # the last reset's
        self.dropped = self.late = self.frames = 0
        self._steps, self._tick = 0, -1
        self._last_cmd: np.ndarray | None = None
        self._applied = np.zeros(24)  # the command the motors have (physical rest lengths)
        self._pending: tuple[np.ndarray, int] | None = None  # a late frame and its arrival step

    def _rng(self, seed: int, name: str) -> np.random.Generator:
        return np.random.default_rng([seed, _STREAM, pt.Perturbation.names().index(name)])

    # --- reset ---------------------------------------------------------------------------

    def reset(self, seed: int) -> None:
        """Draw this trial's robot (before the reset settles it)."""
        p, robot, ph = self.p, self.cfg.robot, self.physics
        if p.mass:
            f = _factor(self._rng(seed, "mass"), pt.MASS_FRAC * p.mass, 6, floor=0.1)
            transverse, axial = robot.bar.inertia_kg_m2
            for body, fk in zip(self._bars, f, strict=True):
                body.setMass(robot.bar.mass_kg * fk)
                body.setMomentOfInertia(transverse * fk, transverse * fk, axial * fk, 0.0, 0.0, 0.0)
        if p.friction:  # DART takes the smaller of the two shapes' coefficients
            mu = robot.friction * float(
                _factor(self._rng(seed, "friction"), pt.FRICTION_FRAC * p.friction)
            )
            for aspect in self._surfaces:
                aspect.setFrictionCoeff(mu)
        if p.cable_stiffness:
            f = _factor(
                self._rng(seed, "cable_stiffness"), pt.STIFFNESS_FRAC * p.cable_stiffness, floor=0.1
            )
            ph.params[kernel.P_K] = robot.cable.stiffness_n_m * float(f)
        if p.cable_damping:
            f = _factor(self._rng(seed, "cable_damping"), pt.DAMPING_FRAC * p.cable_damping)
            ph.params[kernel.P_C] = robot.cable.damping_n_s_m * float(f)
        if p.imu_mount:
            deg = pt.IMU_MOUNT_DEG * p.imu_mount
            self.sensors.mount = self._mount0 @ mount_errors(self._rng(seed, "imu_mount"), deg, deg)
        if p.spool:
            s = p.spool
            self.true_spools = self.assumed.perturbed(
                self._rng(seed, "spool"),
                min(pt.SPOOL_RADIUS_FRAC * s, 0.9),
                min(pt.SPOOL_LAYER_FRAC * s, 1.0),
                pt.SPOOL_OFFSET_M * s,
            )
            self.sensors.spools = self.true_spools
        if p.motor:
            lo, hi = pt.MOTOR_TAU_S
            motor = self._rng(seed, "motor").uniform(lo, hi, 24)
            self.tau_s = p.motor * (pt.MOTOR_P_LAG_S + motor)
        if p.can_drop:
            self._can = self._rng(seed, "can_drop")
        self._seed = seed

    def settled(self) -> None:
        """After the reset has settled the robot and drawn the sensors' biases."""
        p = self.p
        if p.gyro_bias:
            rng = self._rng(self._seed, "gyro_bias")
            self.sensors.gyro_bias = self.sensors.gyro_bias + rng.normal(
                scale=pt.GYRO_BIAS_RAD_S * p.gyro_bias, size=(24, 3)
            )
            self.sensors.accel_bias = self.sensors.accel_bias + rng.normal(
                scale=pt.ACCEL_BIAS_M_S2 * p.gyro_bias, size=(24, 3)
            )
        self._applied = self.physics.target_m.copy()
        self._pending, self._last_cmd = None, None
        self._steps, self._tick = 0, -1
        self.dropped = self.late = self.frames = 0

    # --- stepping ------------------------------------------------------------------------

    def command(self, target_rest_m: np.ndarray) -> Callable[..., None]:
        """Take ``Episode.step``'s target; return what advances the physics (``Physics.step``'s
        signature; the target it is given is ignored in favour of what reached the motors)."""
        t = np.asarray(target_rest_m, dtype=np.float64)
        if t.shape != (24,) or not np.all(np.isfinite(t)):
            raise ConfigError("target rest lengths must be 24 finite numbers")
        tick = self._steps // self.cfg.substeps
        if tick != self._tick or self._last_cmd is None or not np.array_equal(t, self._last_cmd):
            self._tick, self._last_cmd = tick, t.copy()
            self._frame(t)
        return self.run

    def _frame(self, target: np.ndarray) -> None:
        self.frames += 1
        cmd = np.clip(target, *self.cfg.robot.rest_bounds_m)  # as the service and the kernel do
        if self.p.spool:  # the service winds to assumed.angle(target); the true spool pays out
            cmd = self.true_spools.rest_length(self.assumed.angle(target))
        if self._can is not None:
            u = float(self._can.uniform())
            drop = min(pt.CAN_DROP_P * self.p.can_drop, 1.0)
            if u < drop:
                self.dropped += 1
                return
            if u < drop + pt.CAN_LATE_P * self.p.can_drop:
                self.late += 1
                self._pending = (cmd, self._steps + self._late_steps)
                return
        self._applied, self._pending = cmd, None

    def run(self, _target: Any = None, substeps: int | None = None, check: bool = True) -> None:
        ph = self.physics
        n = self.cfg.substeps if substeps is None else substeps
        chunk = max(1, round(LAG_CHUNK_S / self.cfg.physics_dt_s))
        while n > 0:
            m = n
            if self._pending is not None:
                due = self._pending[1] - self._steps
                if due <= 0:
                    self._applied, self._pending = self._pending[0], None
                    continue
                m = min(m, due)
            goal = self._applied
            if self.tau_s is not None:
                m = min(m, chunk)
                a = 1.0 - np.exp(-m * self.cfg.physics_dt_s / self.tau_s)
                rest = ph.rest_m
                goal = rest + a * (self._applied - rest)
            ph.step(goal, m, check=False)
            self._steps += m
            n -= m
        if check:
            ph.check()
