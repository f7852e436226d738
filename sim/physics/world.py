"""The DART world of SBv2: six free bars, end-cap contact spheres and tube capsules, terrain,
cables in the kernel.

``Physics`` is the bare simulator: generalised state in and out, one control step at a time. The
episode logic (resets, waypoints, sensors) lives in ``sim.physics.episode`` and ``sim.physics.sensors``.

The six bars are FreeJoint trees of one Skeleton with self-collision off (the cables are forces,
not constraints). Bar k's body frame has its z axis along the bar, from node 2k to node 2k+1.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from onboard.robot.orientation import matrix_to_rotvec, rotvecs_to_matrices  # (defined there)
from onboard.robot.topology import topology
from sim.physics import kernel
from sim.physics.errors import ConfigError, SimulationDiverged
from sim.physics.params import SimConfig
from sim.physics.terrain import Terrain, mesh_file

TUBE_SEGMENTS = 4  # capsules per bar tube (mesh terrains)


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rotation vector ``[3]`` -> ``[3, 3]`` (Rodrigues)."""
    out = np.empty((3, 3))
    kernel._rotation(np.ascontiguousarray(rv, dtype=np.float64), out)
    return out


def bar_frame(
    axis: np.ndarray, roll_rad: float = 0.0, toward: np.ndarray | None = None
) -> np.ndarray:
    """A rotation whose z column is the unit ``axis``; its x column points along ``toward``
    (made perpendicular to the axis) or an arbitrary perpendicular, then turned by ``roll_rad``."""
    z = axis / np.linalg.norm(axis)
    x = np.zeros(3)
    if toward is not None:
        x = toward - (toward @ z) * z
    if np.linalg.norm(x) < 1e-9:
        helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    return np.stack([c * x + s * y, -s * x + c * y, z], axis=1)


def generalized_from_nodes(q: np.ndarray, rolls: np.ndarray | None = None) -> np.ndarray:
    """Generalised positions ``[36]`` placing each bar between its two nodes (``q [12, 3]``).

    Each bar's body x axis points toward its parallel partner bar (the roll the kernel's roll
    spring holds), turned by ``rolls[k]`` if given.
    """
    g = np.zeros(36)
    for k in range(6):
        a, b = q[2 * k], q[2 * k + 1]
        partner = 0.5 * (q[2 * (k ^ 1)] + q[2 * (k ^ 1) + 1]) - 0.5 * (a + b)
        r = bar_frame(b - a, 0.0 if rolls is None else float(rolls[k]), partner)
        g[6 * k : 6 * k + 3] = matrix_to_rotvec(r)
        g[6 * k + 3 : 6 * k + 6] = 0.5 * (a + b)
    return g


class Physics:
    """One DART world with the robot and a terrain.

    Args:
        cfg: simulation configuration (system, robot parameters, time steps).
        terrain: the ground.
    """

    def __init__(self, cfg: SimConfig, terrain: Terrain) -> None:
        import dartpy as dart  # heavy: imported only when a world is built

        self.cfg = cfg
        self.terrain = terrain
        self._dart = dart
        robot = cfg.robot
        self.b = robot.b
        # the bars' tubes: capsules along the body's z, cap to cap. Not on Flat: a plane meets a
        # segment first at one of its ends, where the end cap's larger sphere already is, so
        # there a tube could never touch and would only cost collision checks (0: no tubes)
        self.tube_radius_m = robot.bar.tube_radius_m if terrain.kind != "flat" else 0.0
        topo = topology()
        self.cables = np.ascontiguousarray(topo.cables, dtype=np.int64)

        world = dart.simulation.World()
        world.setTimeStep(cfg.physics_dt_s)
        world.setGravity([0.0, 0.0, -cfg.system.gravity_m_s2])
        detectors = {
            "bullet": dart.collision.BulletCollisionDetector,
            "ode": dart.collision.OdeCollisionDetector,
            "dart": dart.collision.DARTCollisionDetector,
        }
        self._detector = detectors[cfg.collision_detector]
        world.getConstraintSolver().setCollisionDetector(self._detector())
        world.addSkeleton(self._ground(terrain))

        sk = dart.dynamics.Skeleton("superball")
        transverse, axial = robot.bar.inertia_kg_m2
        for k in range(6):
            _, body = sk.createFreeJointAndBodyNodePair(None)
            body.setName(f"bar{k}")
            body.setMass(robot.bar.mass_kg)
            body.setMomentOfInertia(transverse, transverse, axial, 0.0, 0.0, 0.0)
            for sign in (-1.0, 1.0):
                shape = body.createShapeNode(dart.dynamics.SphereShape(robot.bar.endcap_radius_m))
                tf = dart.math.Isometry3()
                tf.set_translation([0.0, 0.0, sign * self.b / 2])
                shape.setRelativeTransform(tf)
                shape.createCollisionAspect()
                shape.createVisualAspect()
                shape.createDynamicsAspect().setFrictionCoeff(robot.friction)
            if self.tube_radius_m > 0:
                self._add_tube(body, self.tube_radius_m, robot.friction)
        sk.disableSelfCollisionCheck()
        world.addSkeleton(sk)
        self.world: Any = world
        self.skeleton: Any = sk

        lo, hi = robot.rest_bounds_m
        self.params = np.zeros(kernel.N_PARAMS)
        self.params[kernel.P_HALF_LEN] = self.b / 2
        self.params[kernel.P_K] = robot.cable.stiffness_n_m
        self.params[kernel.P_C] = robot.cable.damping_n_s_m
        self.params[kernel.P_RATE_DT] = cfg.system.rate_m_s * cfg.physics_dt_s
        self.params[kernel.P_LO] = lo
        self.params[kernel.P_HI] = hi
        self.params[kernel.P_TMAX] = robot.cable.max_tension_n
        self.params[kernel.P_SPIN] = robot.bar.roll_damping_n_m_s
        self.params[kernel.P_ROLL_K] = robot.bar.roll_stiffness_n_m_rad
        self._buf = np.zeros(kernel.N_BUF)
        self._buf[kernel.B_REST : kernel.B_TENSION] = robot.neutral_rest_length_m
        kernel.warm_up()

    def _add_tube(self, body: Any, radius_m: float, friction: float) -> None:
        """The bar's tube as TUBE_SEGMENTS end-to-end capsules (together the one capsule from
        cap centre to cap centre): against a mesh each checks the triangles under its own
        bounding box, far fewer than under the whole bar's."""
        dart = self._dart
        piece = self.b / TUBE_SEGMENTS
        for i in range(TUBE_SEGMENTS):
            tube = body.createShapeNode(dart.dynamics.CapsuleShape(radius_m, piece))
            tf = dart.math.Isometry3()
            tf.set_translation([0.0, 0.0, -self.b / 2 + (i + 0.5) * piece])
            tube.setRelativeTransform(tf)
            tube.createCollisionAspect()
            tube.createDynamicsAspect().setFrictionCoeff(friction)

    def _ground(self, terrain: Terrain) -> Any:
        dart = self._dart
        if terrain.kind == "flat":
            sk = dart.dynamics.Skeleton("ground")
            joint, body = sk.createWeldJointAndBodyNodePair(None)
            body.createShapeNode(dart.dynamics.BoxShape([1000.0, 1000.0, 1.0]))
            tf = dart.math.Isometry3()
            tf.set_translation([0.0, 0.0, -0.5])
            joint.setTransformFromParentBodyNode(tf)
        else:
            path = mesh_file(terrain)
            urdf = (
                '<?xml version="1.0"?><robot name="ground"><link name="ground">'
                f'<collision><geometry><mesh filename="{path}"/></geometry></collision>'
                f'<visual><geometry><mesh filename="{path}"/></geometry></visual>'
                "</link></robot>"
            )
            sk = dart.utils.DartLoader().parseSkeletonString(urdf, f"file://{path.parent}/")
            if sk is None:
                raise ConfigError(f"DART could not load the terrain mesh {path}")
            sk.setName("ground")
            body = sk.getBodyNode(0)
        sk.setMobile(False)
        for i in range(body.getNumShapeNodes()):
            sn = body.getShapeNode(i)
            if not sn.hasCollisionAspect():
                sn.createCollisionAspect()
            dyn = sn.getDynamicsAspect() if sn.hasDynamicsAspect() else sn.createDynamicsAspect()
            dyn.setFrictionCoeff(self.cfg.robot.friction)
        return sk

    # --- state ---------------------------------------------------------------------------

    def set_state(
        self,
        gpos: np.ndarray,
        gvel: np.ndarray,
        rest_m: np.ndarray,
        target_m: np.ndarray | None = None,
    ) -> None:
        """Set generalised positions/velocities ``[36]`` and rest lengths ``[24]``.

        Raises:
            ConfigError: a non-finite or wrongly shaped input (DART would silently replace it).
        """
        for name, value, n in (("gpos", gpos, 36), ("gvel", gvel, 36), ("rest_m", rest_m, 24)):
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape != (n,) or not np.all(np.isfinite(arr)):
                raise ConfigError(f"{name} must be {n} finite numbers")
        self.skeleton.setPositions(np.asarray(gpos, dtype=np.float64))
        self.skeleton.setVelocities(np.asarray(gvel, dtype=np.float64))
        self._buf[kernel.B_REST : kernel.B_TARGET] = rest_m
        self._buf[kernel.B_TARGET : kernel.B_TENSION] = rest_m if target_m is None else target_m
        self._buf[kernel.B_TENSION : kernel.B_FORCES] = 0.0
        self.world.setTime(0.0)
        # a fresh collision detector: Bullet keeps contact manifolds from step to step, and
        # against a mesh (Rough, Ascent) the old ones changed what the same reset did after
        # another trial (6 cm at the end of a reset); about 50 ms on the Rough mesh
        self.world.getConstraintSolver().setCollisionDetector(self._detector())

    def snapshot(self) -> np.ndarray:
        """The whole dynamic state as one array (generalised positions and velocities, rest
        lengths, targets, tensions, forces), for ``restore``."""
        gpos, gvel = self.generalized()
        return np.concatenate([gpos, gvel, self._buf])

    def restore(self, state: np.ndarray, fresh_contacts: bool = True) -> None:
        """Put back a ``snapshot``. The clock keeps running, and the collision detector is a
        fresh one (as ``set_state`` makes), so Bullet's contact manifolds are not restored:
        stepping on from a restored state reproduces the original only to within that.
        ``fresh_contacts=False`` keeps the detector and its manifolds from before the restore
        (a close model, without a fresh detector's time and memory: ``docs/platform-facts.md``)."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (72 + len(self._buf),) or not np.all(np.isfinite(state)):
            raise ConfigError(f"a snapshot is {72 + len(self._buf)} finite numbers")
        self.skeleton.setPositions(state[:36])
        self.skeleton.setVelocities(state[36:72])
        self._buf[:] = state[72:]
        if fresh_contacts:
            self.world.getConstraintSolver().setCollisionDetector(self._detector())

    def generalized(self) -> tuple[np.ndarray, np.ndarray]:
        return self.skeleton.getPositions(), self.skeleton.getVelocities()

    def nodes(self) -> tuple[np.ndarray, np.ndarray]:
        """Node positions and velocities, each ``[12, 3]``."""
        gpos, gvel = self.generalized()
        x, v = np.empty((12, 3)), np.empty((12, 3))
        kernel.node_states(gpos, gvel, self.b / 2, x, v)
        return x, v

    def bar_rotations(self) -> np.ndarray:
        """``[6, 3, 3]`` body-to-world rotations."""
        return rotvecs_to_matrices(self.skeleton.getPositions().reshape(6, 6)[:, :3])

    @property
    def rest_m(self) -> np.ndarray:
        """Current rest lengths ``[24]``, m (a view; the kernel updates it)."""
        return self._buf[kernel.B_REST : kernel.B_TARGET]

    @property
    def target_m(self) -> np.ndarray:
        return self._buf[kernel.B_TARGET : kernel.B_TENSION]

    @property
    def tension_n(self) -> np.ndarray:
        """Cable tensions ``[24]``, N, as of the last physics step."""
        return self._buf[kernel.B_TENSION : kernel.B_FORCES]

    @property
    def time_s(self) -> float:
        return float(self.world.getTime())

    # --- stepping ------------------------------------------------------------------------

    def step(self, target_m: np.ndarray, substeps: int | None = None, check: bool = True) -> None:
        """Advance one control period (or ``substeps`` physics steps) toward ``target_m`` ``[24]``.

        Raises:
            SimulationDiverged: the state became non-finite or faster than ``max_speed_m_s``
                (checked at the end unless ``check`` is False).
        """
        target = np.asarray(target_m, dtype=np.float64)
        if target.shape != (24,) or not np.all(np.isfinite(target)):
            raise ConfigError("target rest lengths must be 24 finite numbers")
        buf = self._buf
        buf[kernel.B_TARGET : kernel.B_TENSION] = target
        sk, world, params, cables = self.skeleton, self.world, self.params, self.cables
        forces = buf[kernel.B_FORCES : kernel.B_X]
        step_kernel, get_pos, get_vel, set_forces, world_step = (
            kernel.cable_step,
            sk.getPositions,
            sk.getVelocities,
            sk.setForces,
            world.step,
        )
        for _ in range(self.cfg.substeps if substeps is None else substeps):
            step_kernel(get_pos(), get_vel(), buf, params, cables)
            set_forces(forces)
            world_step()
        if check:
            self.check()

    def check(self) -> None:
        """Raise ``SimulationDiverged`` if the state is non-finite or blown up."""
        gpos, gvel = self.generalized()
        if not (np.all(np.isfinite(gpos)) and np.all(np.isfinite(gvel))):
            raise SimulationDiverged(f"non-finite state at t={self.time_s:.3f} s")
        speed = float(np.max(np.abs(gvel)))  # m/s for bar centres, rad/s for spins
        if speed > self.cfg.max_speed_m_s:
            raise SimulationDiverged(
                f"state blew up at t={self.time_s:.3f} s: |velocity| {speed:.1f} > {self.cfg.max_speed_m_s}"
            )
