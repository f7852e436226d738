"""Evaluation on the robot's own sensing: a bundle run through the onboard estimation
path in lock-step with the simulator, so the waypoint task of ``toolchain.evaluate`` scores what
the service would do with the same sensors.

Every 20 ms sensor period (the service's PID rate) the simulator's module readings (``sim.physics.sensors``:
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

Training uses the same controller (``policy_onnx``: the iteration's policy behind the bundle's
classifier; ``docs/training.md``, "Training on onboard sensing"): the decision carries the
policy's reduced action in the frame the service chose, so rollouts add their exploration noise
there, and whether the tick had an observation at all (``Decision.observed``).

``oracle`` replaces parts of the estimate by the truth, to find where the onboard gap comes
from: ``"face"`` (the classifier answers the true bottom face; the debouncer still runs),
``"rest"`` (the observation's rest lengths are the true ones instead of the fused encoders).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.bundle import Bundle, inference_session, load_bundle
from onboard.control import PolicyStep
from onboard.robot.orientation import face_heading_angle, horizontal_angle
from onboard.robot.remap import Remap, reduce_cables, select
from onboard.robot.topology import topology
from onboard.sensing import Fusion, SensorTable
from onboard.spool import SpoolParams
from sim.physics.episode import Episode, Step
from toolchain.controllers import ControllerSpec, ControllerStats, Decision

SENSOR_PERIODS = 5  # sensor (PID) periods per control tick: 50 Hz / 10 Hz
DEBOUNCE = 3  # the service's default ([control] debounce, onboard.config)
ORACLES = ("face", "rest")


class _TrueFace:
    """A bundle whose classifier answers ``face`` (set by the controller each tick)."""

    def __init__(self, bundle: Bundle) -> None:
        self._bundle = bundle
        self.face = 0

    def classify(self, features: np.ndarray) -> int:
        return self.face

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bundle, name)


class OnboardSensingController:
    """A bundle behind the service's estimation path (module docstring). Interface of
    ``toolchain.controllers.ReducedController`` plus ``sense``, which ``run_trial`` calls after
    each of the ``sensor_periods`` physics slices of a control step."""

    sensor_periods = SENSOR_PERIODS
    layout = 1  # the service runs layout 1 policies

    def __init__(
        self,
        bundle_dir: str,
        rest_bounds_m: tuple[float, float],
        debounce: int = DEBOUNCE,
        oracle: tuple[str, ...] = (),
        policy_onnx: bytes | None = None,
    ) -> None:
        bundle = load_bundle(bundle_dir)
        if policy_onnx is not None:  # training: this iteration's policy, the bundle's classifier
            bundle = dataclasses.replace(bundle, _policy=inference_session(policy_onnx))
        self.bundle = bundle
        unknown = set(oracle) - set(ORACLES)
        if unknown:
            raise ValueError(f"unknown oracle {sorted(unknown)} (known: {ORACLES})")
        self.oracle = tuple(oracle)
        self._true_face = _TrueFace(bundle) if "face" in oracle else None
        self.debounce = debounce
        self.name = self.bundle.info.controller or "bundle"
        self.bounds = rest_bounds_m
        self.spools = SpoolParams.nominal()
        self.topo = topology()
        self.reset()

    def reset(self) -> None:
        self.table = SensorTable()
        self.fusion = Fusion(self.spools)
        self.policy = PolicyStep(
            self._true_face or self.bundle,  # type: ignore[arg-type]
            0.0,
            self.debounce,
            self.bounds,
        )
        self.remap: Remap | None = None  # the last frame the service chose
        self.targets: np.ndarray | None = None
        self.faces = 0  # control ticks with a debounced face
        self.wrong = 0  # ... of which the debounced face was not the true bottom face
        self._sensed = False

    @property
    def kicks(self) -> int:
        """Stall kicks the service's policy step started (its bundle's stall rule)."""
        return self.policy.stall.kicks if self.policy.stall is not None else 0

    def stats(self) -> ControllerStats:
        return ControllerStats(kicks=self.kicks, face_ticks=self.faces, face_wrong=self.wrong)

    def sense(self, step: Step) -> None:
        s = step.sensors
        self.table.take_readings(s.encoder_rad, s.accel_m_s2, s.gyro_rad_s)
        self.fusion.track(self.table, 0.1 / self.sensor_periods)  # starts from the accelerometers
        self._sensed = True

    def _heading_of(self, step: Step, goal_dir: np.ndarray) -> Callable[[int], float]:
        q = step.truth.node_pos_m
        goal = horizontal_angle(goal_dir)

        def heading_of(face: int) -> float:
            a, b, c = (int(n) for n in self.topo.faces[face])
            return goal - face_heading_angle(q, (a, b, c), int(self.topo.face_type[face]))

        return heading_of

    def decide(self, step: Step, goal_dir: np.ndarray) -> Decision:
        if not self._sensed:
            self.sense(step)
        fused = self.fusion.fuse(self.table)
        if self._true_face is not None:
            self._true_face.face = step.truth.bottom_face
        seen = fused
        if "rest" in self.oracle:  # the observation from the true rest lengths
            seen = dataclasses.replace(fused, rest_length_m=step.truth.rest_length_m.copy())
        res = self.policy.step(seen, self._heading_of(step, goal_dir))
        if res.face is not None:
            self.faces += 1
            self.wrong += int(res.face != step.truth.bottom_face)
        observed = res.targets_m is not None and res.remap is not None
        if res.targets_m is not None:
            self.targets = res.targets_m
        elif self.targets is None:
            self.targets = fused.rest_length_m.copy()  # acquiring: hold the measured shape
        if res.remap is not None:
            self.remap = res.remap
        # the frame the action is expressed in: the service's, or (before its first face) the
        # true one, which only serves to write the held shape as a reduced action
        h = self.remap if self.remap is not None else select(step.truth.node_pos_m, goal_dir)
        u = reduce_cables(self.targets, h) / self.bundle.bar_length_m
        y = res.observation if observed and res.observation is not None else np.zeros(45)
        return Decision(h, y, u, self.targets, observed=observed)


@dataclass(frozen=True)
class OnboardSensing(ControllerSpec):
    """A bundle behind the service's estimation path (the module docstring), with the
    service's ``debounce`` and the truth in place of the parts ``oracle`` names."""

    bundle: str
    debounce: int = DEBOUNCE
    oracle: tuple[str, ...] = ()

    def build(self, ep: Episode) -> OnboardSensingController:
        return OnboardSensingController(
            self.bundle, ep.cfg.robot.rest_bounds_m, self.debounce, self.oracle
        )

    def as_tuple(self) -> tuple[str, object]:
        return ("onboard-bundle", (self.bundle, self.debounce, tuple(self.oracle)))


@dataclass(frozen=True)
class OnboardPolicy(ControllerSpec):
    """Training on onboard sensing: the policy ``blob`` (ONNX, observation layout 1) behind the
    bundle ``bundle``'s classifier (``docs/training.md``, "Training on onboard sensing")."""

    bundle: str
    blob: bytes

    def build(self, ep: Episode) -> OnboardSensingController:
        from onboard.bundle import policy_layout

        if policy_layout(self.blob) != 1:
            raise ValueError("onboard sensing runs observation layout 1 policies only")
        return OnboardSensingController(
            self.bundle, ep.cfg.robot.rest_bounds_m, policy_onnx=self.blob
        )

    def as_tuple(self) -> tuple[str, object]:
        return ("onboard-onnx", (self.bundle, self.blob))
