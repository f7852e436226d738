"""Episodes: randomised resets, 10 Hz stepping, sensor readings and ground truth, waypoints.

The episode's clock starts at 0 after the reset has settled the robot. Ground truth is returned
beside the sensor readings and never mixed into them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from onboard.robot.orientation import bottom_face, random_rotation, rot_z, rotvecs_to_matrices
from onboard.robot.state import RobotState
from onboard.robot.topology import neutral_nodes, topology
from onboard.spool import SpoolParams
from sim.physics import kernel
from sim.physics.errors import SimulationDiverged
from sim.physics.params import SimConfig
from sim.physics.perturb import Perturbation
from sim.physics.reality_gap import RealityGap
from sim.physics.sensors import NoiseParams, SensorFrame, SensorModel
from sim.physics.terrain import Terrain
from sim.physics.waypoints import (
    WaypointConfig,
    WaypointTracker,
    meandering_path,
    straight_path,
    uphill_path,
)
from sim.physics.world import Physics, generalized_from_nodes

IMU_WINDOW_STEPS = 10
SETTLE_RATE_M_S = 0.5  # rest lengths move this fast toward the random start shape during reset
SETTLE_SHAPE_S = 2.0
SETTLE_REST_S = 1.0
# placements tried before a reset gives up (sim.physics.errors.SimulationDiverged)
RESET_ATTEMPTS = 5


@dataclass(frozen=True)
class ResetConfig:
    """How resets are randomised (paper Sec. 6.2: deformation, orientation, location)."""

    rest_min_b: float = 0.25  # random start rest lengths, uniform in [min, max] * b
    rest_max_b: float = 0.75
    location_radius_m: float = 2.0  # random start within this radius (flat and rough)
    ascent_start_x_m: float = -2.5  # ascent: start on a line at the foot of the slope
    ascent_half_width_m: float = 4.0
    drop_clearance_m: float = 0.05


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Everything the simulator knows, kept apart from the sensor readings."""

    time_s: float
    node_pos_m: np.ndarray  # [12, 3]
    node_vel_m_s: np.ndarray  # [12, 3]
    bar_omega_rad_s: np.ndarray  # [6, 3], world frame
    rest_length_m: np.ndarray  # [24]
    tension_n: np.ndarray  # [24]
    com_m: np.ndarray  # [3]
    com_vel_m_s: np.ndarray  # [3]
    bottom_face: int
    contacts: np.ndarray  # [12] bool: end cap touching the ground

    def robot_state(self) -> RobotState:
        return RobotState(
            self.node_pos_m, self.node_vel_m_s, self.bar_omega_rad_s, self.rest_length_m
        )


def face_down_rotation(face: int, b: float, rng: np.random.Generator) -> np.ndarray:
    """A rotation that turns the neutral shape so that ``face``'s outward normal points down,
    followed by a random turn about the vertical."""
    q = neutral_nodes(b)
    tri = q[topology().faces[face]]
    n = tri.mean(axis=0) - q.mean(axis=0)
    n /= np.linalg.norm(n)
    down = np.array([0.0, 0.0, -1.0])
    v = np.cross(n, down)  # axis * sin(angle) of the turn taking n to down
    s = float(np.linalg.norm(v))
    rv = v / max(s, 1e-12) * np.arctan2(s, float(n @ down))
    return rot_z(rng.uniform(-np.pi, np.pi)) @ rotvecs_to_matrices(rv[None])[0]


@dataclass(frozen=True, eq=False)
class Step:
    """What one control step returns."""

    sensors: SensorFrame
    truth: GroundTruth
    waypoint_event: str | None


def bar_axis_points(q: np.ndarray, b: float, step_m: float = 0.05) -> np.ndarray:
    """Points along every bar's axis (bar k joins nodes 2k and 2k + 1 of ``q`` ``[12, 3]``),
    at most ``step_m`` apart, ends included: ``[n, 3]``."""
    s = np.linspace(0.0, 1.0, int(np.ceil(b / step_m)) + 1)[:, None, None]
    return (q[0::2] + s * (q[1::2] - q[0::2])).reshape(-1, 3)


@dataclass
class Episode:
    """A simulated SBv2 on a terrain, stepped at the control rate.

    Args:
        cfg: simulation configuration.
        terrain: the ground.
        spools: the robot's true spool parameters (default nominal).
        noise: sensor noise (default ``NoiseParams()``).
        waypoints: waypoint settings.
        resets: reset randomisation.
        mount_error: ``[24, 3, 3]`` the modules' IMU mounting errors (``sim.physics.sensors.mount_errors``;
            default none: every module mounted as designed).
        perturb: reality-gap perturbations (``sim.physics.perturb``, ``docs/robustness.md``), drawn from
            each reset's seed; None or all zero: the unperturbed episode, bit for bit.
    """

    cfg: SimConfig
    terrain: Terrain
    spools: SpoolParams = field(default_factory=SpoolParams.nominal)
    noise: NoiseParams = field(default_factory=NoiseParams)
    waypoints: WaypointConfig = field(default_factory=WaypointConfig)
    resets: ResetConfig = field(default_factory=ResetConfig)
    mount_error: np.ndarray | None = None
    perturb: Perturbation | None = None

    def __post_init__(self) -> None:
        self.physics = Physics(self.cfg, self.terrain)
        self.sensor_model = SensorModel(
            self.spools, self.noise, self.cfg.system.gravity_m_s2, self.mount_error
        )
        self.gap: RealityGap | None = None
        if self.perturb is not None and self.perturb.active:
            self.gap = RealityGap(
                self.perturb, self.cfg, self.physics, self.sensor_model, self.spools
            )
        self.rng = np.random.default_rng(0)
        self.tracker = WaypointTracker(np.zeros((1, 2)), self.cfg.robot.b, self.waypoints)
        self._t0 = 0.0
        self._acc = np.zeros((12, 3))
        self.last: Step | None = None
        self.reset_retries = 0  # placements that blew up during a reset and were drawn again

    # --- reset ---------------------------------------------------------------------------

    def reset(
        self,
        seed: int,
        heading_rad: float | None = None,
        constant_heading: bool = False,
        start_rest_m: np.ndarray | None = None,
        face: int | None = None,
        uphill: bool | None = None,
    ) -> Step:
        """Randomised reset (deformation, orientation, location), settled; clock back to 0.

        ``constant_heading`` gives a straight waypoint line (the hardware-style task) along
        ``heading_rad`` (random if None); otherwise a meandering path. ``face`` puts the robot
        down on that face (random yaw) instead of in a random orientation -- a person placing it.
        ``uphill``: the Ascent task's waypoints (``sim.physics.waypoints.uphill_path``); None (the
        default): the terrain's own task, the Ascent task on Ascent unless ``constant_heading``
        asks for a straight line, so that training, evaluation and rendering run one task there.
        """
        rng = np.random.default_rng(seed)
        self.rng = rng
        if self.gap is not None:
            self.gap.reset(seed)
        for attempt in range(RESET_ATTEMPTS):
            try:
                self._place_and_settle(rng, start_rest_m, face)
                break
            except SimulationDiverged:
                # a drop onto a steep Rough facet can wedge a bar and blow the state up while
                # the start shape is formed; the next draw of the same generator places it again
                self.reset_retries += 1
                if attempt == RESET_ATTEMPTS - 1:
                    raise
        ph, b = self.physics, self.cfg.robot.b
        self._t0 = ph.time_s
        self.sensor_model.reset(rng)
        if self.gap is not None:
            self.gap.settled()
        x, _ = ph.nodes()
        com = x.mean(axis=0)
        timeout = None
        if uphill is None:
            uphill = self.terrain.kind == "ascent" and not constant_heading
        if uphill:
            pts, timeout = uphill_path(com, b, rng, self.waypoints), self.waypoints.uphill_timeout_s
        elif constant_heading:
            h = rng.uniform(-np.pi, np.pi) if heading_rad is None else heading_rad
            pts = straight_path(com, h, b, self.waypoints)
        else:
            bounds = None
            if self.terrain.heights_m is not None:  # keep the path on the mesh
                m = self.waypoints.edge_margin_b * b
                x0, x1, y0, y1 = self.terrain.extent_m
                bounds = (x0 + m, x1 - m, y0 + m, y1 - m)
            pts = meandering_path(com, b, rng, self.waypoints, heading_rad, bounds)
        self.tracker = WaypointTracker(pts, b, self.waypoints, timeout)
        self._acc = np.zeros((12, 3))  # at rest after settling
        self.last = self._observe(None)
        return self.last

    def _place_and_settle(
        self, rng: np.random.Generator, start_rest_m: np.ndarray | None, face: int | None
    ) -> None:
        """Draw a start shape, orientation and location from ``rng``, drop the robot there and
        let it form the shape and settle. Raises ``SimulationDiverged``."""
        b = self.cfg.robot.b
        lo, hi = self.cfg.robot.rest_bounds_m
        if start_rest_m is None:
            target = rng.uniform(self.resets.rest_min_b * b, self.resets.rest_max_b * b, 24)
        else:
            target = np.asarray(start_rest_m, dtype=np.float64)
        target = np.clip(target, lo, hi)
        rot = random_rotation(rng) if face is None else face_down_rotation(face, b, rng)
        q = neutral_nodes(b) @ rot.T
        if self.terrain.kind == "ascent":
            xy = np.array(
                [self.resets.ascent_start_x_m, rng.uniform(-1, 1) * self.resets.ascent_half_width_m]
            )
        else:
            r = self.resets.location_radius_m * np.sqrt(rng.uniform())
            a = rng.uniform(-np.pi, np.pi)
            xy = np.array([r * np.cos(a), r * np.sin(a)])
        q[:, :2] += xy
        q[:, 2] += self._clearance(q) + self.resets.drop_clearance_m
        ph = self.physics
        ph.set_state(
            generalized_from_nodes(q),
            np.zeros(36),
            np.full(24, self.cfg.robot.neutral_rest_length_m),
        )
        nominal_rate = ph.params[kernel.P_RATE_DT]
        ph.params[kernel.P_RATE_DT] = SETTLE_RATE_M_S * self.cfg.physics_dt_s
        try:
            for _ in range(round(SETTLE_SHAPE_S / self.cfg.control_dt_s)):
                ph.step(target)
        finally:
            ph.params[kernel.P_RATE_DT] = nominal_rate
        for _ in range(round(SETTLE_REST_S / self.cfg.control_dt_s)):
            ph.step(target)

    def _clearance(self, q: np.ndarray) -> float:
        """How far nodes ``q`` ``[12, 3]`` must rise for every end cap and every bar's tube
        (sampled every 5 cm) to clear the ground."""
        bar = self.cfg.robot.bar
        ground = self.terrain.height(q[:, 0], q[:, 1])
        lift = float(np.max(ground - q[:, 2])) + bar.endcap_radius_m
        tube = self.physics.tube_radius_m  # 0 where the world has no tubes (Flat)
        if tube > 0:
            pts = bar_axis_points(q, bar.length_m)
            z = self.terrain.height(pts[:, 0], pts[:, 1])
            lift = max(lift, float(np.max(z - pts[:, 2])) + tube)
        return lift

    # --- stepping ------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        return self.physics.time_s - self._t0

    def step(self, target_rest_m: np.ndarray, physics_steps: int | None = None) -> Step:
        """One control period (or ``physics_steps``) toward ``target_rest_m`` ``[24]`` (m, physical
        cable order).

        Raises:
            SimulationDiverged: see ``Physics.step``.
        """
        ph = self.physics
        n = self.cfg.substeps if physics_steps is None else physics_steps
        w = min(IMU_WINDOW_STEPS, n)
        run = ph.step if self.gap is None else self.gap.command(target_rest_m)
        run(target_rest_m, n - w, check=False)
        _, v0 = ph.nodes()
        run(target_rest_m, w)
        _, v1 = ph.nodes()
        self._acc = (v1 - v0) / (w * self.cfg.physics_dt_s)
        truth = self.truth()
        event = self.tracker.update(truth.com_m[:2], self.time_s)
        self.last = self._observe(event, truth)
        return self.last

    def truth(self) -> GroundTruth:
        ph = self.physics
        x, v = ph.nodes()
        gpos, gvel = ph.generalized()
        omega = gvel.reshape(6, 6)[:, :3].copy()
        ground = self.terrain.height(x[:, 0], x[:, 1])
        contacts = x[:, 2] - ground < self.cfg.robot.bar.endcap_radius_m + 0.01
        return GroundTruth(
            time_s=self.time_s,
            node_pos_m=x,
            node_vel_m_s=v,
            bar_omega_rad_s=omega,
            rest_length_m=ph.rest_m.copy(),
            tension_n=ph.tension_n.copy(),
            com_m=x.mean(axis=0),
            com_vel_m_s=v.mean(axis=0),
            bottom_face=bottom_face(x),
            contacts=contacts,
        )

    def _observe(self, event: str | None, truth: GroundTruth | None = None) -> Step:
        truth = self.truth() if truth is None else truth
        sensors = self.sensor_model.read(
            truth.time_s,
            truth.rest_length_m,
            self.physics.bar_rotations(),
            truth.bar_omega_rad_s,
            self._acc,
            self.rng,
        )
        return Step(sensors, truth, event)

    def goal_direction(self) -> np.ndarray:
        """Unit ground-plane direction to the active waypoint, ``[2]``."""
        assert self.last is not None
        return self.tracker.goal_direction(self.last.truth.com_m[:2])
