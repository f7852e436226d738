"""Evaluation on the robot's own sensing (issue 17): a bundle run through the onboard estimation
path in lock-step with the simulator, so the waypoint task of ``toolchain.evaluate`` scores what
the service would do with the same sensors.

Every 20 ms sensor period (the service's PID rate) the simulator's module readings (``sim.sensors``:
encoder angles, accelerometers, gyros, with their noise) go into an ``onboard.sensing.SensorTable``
and the service's ``Fusion`` advances its gravity filter; every 100 ms control tick the service's
``onboard.control.PolicyStep`` runs on the fused data: the bundle's kNN classifier, the debouncer,
the selection on the estimated frame, the observation from fused rest lengths and gyros, the
policy. The desired direction comes from the task, as the paper's higher layer of autonomy gives
it (Sec. 3.2): the true direction to the waypoint, measured from the heading of the face the
service believes is at the bottom (``PolicyStep.step``'s ``heading_of``). While the classifier is
still being debounced the last targets are kept, as the service holds its shape.

Not modelled here (HIL, ``sim.hil``, covers them): the CAN bus, the spool PID and motor lag (the
targets go to the simulator's rate-limited cables as in every other evaluation), the tick's
command latency.
"""

from __future__ import annotations

import numpy as np

from onboard.bundle import load_bundle
from onboard.control import PolicyStep
from onboard.robot.orientation import face_heading_angle, horizontal_angle
from onboard.robot.topology import topology
from onboard.sensing import Fusion, SensorTable
from onboard.spool import SpoolParams
from sim.episode import Step
from toolchain.controllers import Decision

SENSOR_PERIODS = 5  # sensor (PID) periods per control tick: 50 Hz / 10 Hz
DEBOUNCE = 3  # the service's default ([control] debounce, onboard.config)


class OnboardSensingController:
    """A bundle behind the service's estimation path (module docstring). Interface of
    ``toolchain.controllers.ReducedController`` plus ``sense``, which ``run_trial`` calls after
    each of the ``sensor_periods`` physics slices of a control step."""

    sensor_periods = SENSOR_PERIODS

    def __init__(
        self, bundle_dir: str, rest_bounds_m: tuple[float, float], debounce: int = DEBOUNCE
    ) -> None:
        self.bundle = load_bundle(bundle_dir)
        self.debounce = debounce
        self.name = str(self.bundle.manifest.get("controller", "bundle"))
        self.bounds = rest_bounds_m
        self.spools = SpoolParams.nominal()
        self.topo = topology()
        self.reset()

    def reset(self) -> None:
        self.table = SensorTable()
        self.fusion = Fusion(self.spools)
        self.policy = PolicyStep(self.bundle, 0.0, self.debounce, self.bounds)
        self.targets: np.ndarray | None = None
        self.faces = 0  # control ticks with a debounced face
        self.wrong = 0  # ... of which the debounced face was not the true bottom face
        self._sensed = False

    def sense(self, step: Step) -> None:
        s = step.sensors
        self.table.encoder_rad[:] = s.encoder_rad
        self.table.accel[:] = s.accel_m_s2
        self.table.gyro[:] = s.gyro_rad_s
        self.fusion.track(self.table, 0.1 / self.sensor_periods)  # starts from the accelerometers
        self._sensed = True

    def _heading_of(self, step: Step, goal_dir: np.ndarray):  # type: ignore[no-untyped-def]
        q = step.truth.node_pos_m
        goal = horizontal_angle(goal_dir)

        def heading_of(face: int) -> float:
            nodes = tuple(int(n) for n in self.topo.faces[face])
            return goal - face_heading_angle(q, nodes, int(self.topo.face_type[face]))  # type: ignore[arg-type]

        return heading_of

    def decide(self, step: Step, goal_dir: np.ndarray) -> Decision:
        if not self._sensed:
            self.sense(step)
        fused = self.fusion.fuse(self.table)
        res = self.policy.step(fused, self._heading_of(step, goal_dir))
        if res.face is not None:
            self.faces += 1
            self.wrong += int(res.face != step.truth.bottom_face)
        if res.targets_m is not None:
            self.targets = res.targets_m
        elif self.targets is None:
            self.targets = fused.rest_length_m.copy()  # acquiring: hold the measured shape
        y = res.observation if res.observation is not None else np.zeros(45)
        return Decision(res.remap, y, np.zeros(24), self.targets)  # type: ignore[arg-type]
