"""Controllers the toolchain can roll out and evaluate.

Every controller goes through the symmetry-reduced path of the paper's Fig. 7: selection j(x) from
the state and the commanded direction, observation by the shared ``onboard.robot.layout``
function, a reduced action, and H_j^-1 back to the 24 physical cables.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from typing import Protocol

import numpy as np

from onboard.robot.layout import ACT_DIM, OBS_DIMS, act, extra_inputs
from onboard.robot.orientation import bottom_face
from onboard.robot.remap import Remap, candidates, select
from onboard.robot.selection import SelectionRule, Selector
from onboard.robot.stall import StallKick, StallRule
from onboard.robot.symmetry import symmetry_group
from onboard.robot.topology import topology
from sim.physics.episode import Episode, GroundTruth, Step

# y [45] (layouts 2 and 3: [47], [57]) -> u [24] (units of b)
ReducedPolicy = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True, eq=False)
class Decision:
    """What a controller decided on one tick."""

    remap: Remap
    observation: np.ndarray  # [45] (layouts 2 and 3: [47], [57])
    reduced_action: np.ndarray  # [24], units of b
    target_rest_m: np.ndarray  # [24], physical order
    # whether the policy ran on an observation this tick (onboard sensing: not while the
    # bottom face is still being acquired, when the shape is held)
    observed: bool = True


@dataclass(frozen=True)
class ControllerStats:
    """What a controller counted over one trial (since its ``reset``)."""

    kicks: int = 0  # stall kicks started (onboard.robot.stall; 0 without a rule)
    face_ticks: int = 0  # onboard sensing: control ticks with a debounced face
    face_wrong: int = 0  # ... of which the face was not the true bottom face
    extra: dict[str, float] = field(default_factory=dict)  # its own (the planner's budget)


class Controller(Protocol):
    """What evaluation (``toolchain.evaluate.run_trial``) and rollouts (``toolchain.rollout.
    collect``) drive: ``ReducedController`` on the simulator's state,
    ``toolchain.onboard_eval.OnboardSensingController`` on the service's estimation path, and
    ``toolchain.planner.Planner`` (docs/architecture.md, "Add a controller")."""

    # 1: it decides on the state at the tick; n > 1: the control period runs in n slices and
    # ``sense`` gets the step after each (the service's sensor rate)
    sensor_periods: int
    layout: int  # the observation layout its decisions record (docs/layout.md)

    def reset(self) -> None:
        """A new episode: forget what the last one left (hysteresis, counts, filters)."""

    def sense(self, step: Step) -> None:
        """One sensor slice of the control period (``sensor_periods`` > 1 only)."""

    def decide(self, step: Step, goal_dir: np.ndarray) -> Decision:
        """The targets for the next control period toward ``goal_dir`` (world, ``[2]``)."""

    def stats(self) -> ControllerStats:
        """What it counted since ``reset``."""


def unreduced_frame(q: np.ndarray) -> Remap:
    """The symmetry-off ablation's "frame" (Sec. 6.5): the identity relabeling and the world
    axes, whatever the bottom face; the policy sees physical cables and world directions."""
    mu = bottom_face(q)
    return Remap(
        j=_identity_j(), face=mu, face_type=int(topology().face_type[mu]), reflect=False,
        heading_rad=0.0, A=np.eye(3),
    )  # fmt: skip


@cache
def _identity_j() -> int:
    g = symmetry_group()
    return next(j for j in range(len(g.matrices)) if np.array_equal(g.node_perm[j], np.arange(12)))


def frame(q: np.ndarray, goal_dir: np.ndarray, symmetry: bool = True) -> Remap:
    """The frame a controller works in: Eq. 10's selection, or the unreduced one."""
    return select(q, goal_dir) if symmetry else unreduced_frame(q)


class ReducedController:
    """Runs a reduced-space policy ``y -> u`` on the simulator's state (ground-truth selection;
    ``symmetry=False``: the unreduced frame of the ablation). ``selection``: the frame rule
    (``onboard.robot.selection``; default Eq. 10). ``stall``: stall recovery above the policy
    (``onboard.robot.stall``; default none, the paper's controller), on the true bottom face.
    ``layout``: the observation layout the policy reads (``docs/layout.md``; 2 adds the support
    tilt, 3 the C-step's state, from the true state). Call ``reset`` at the start of each
    episode (the rule's hysteresis and the stall count remember). A ``Controller``."""

    sensor_periods = 1

    def __init__(
        self,
        policy: ReducedPolicy,
        bar_length_m: float,
        name: str = "policy",
        symmetry: bool = True,
        selection: SelectionRule | None = None,
        stall: StallRule | None = None,
        layout: int = 1,
    ) -> None:
        if layout not in OBS_DIMS:
            raise ValueError(f"observation layout {layout} is none of {sorted(OBS_DIMS)}")
        self.policy = policy
        self.layout = layout
        self.b = bar_length_m
        self.name = name
        self.symmetry = symmetry
        self.selection = selection or SelectionRule()
        self._selector = Selector(self.selection)
        self.stall: StallKick | None = None
        self.set_stall(stall)

    def set_stall(self, rule: StallRule | None) -> None:
        self.stall = StallKick(rule) if rule is not None else None

    @property
    def kicks(self) -> int:
        """Stall kicks started since the last reset (0 without a stall rule)."""
        return self.stall.kicks if self.stall is not None else 0

    def reset(self) -> None:
        self._selector.reset()
        if self.stall is not None:
            self.stall.reset()

    def sense(self, step: Step) -> None:
        """Nothing: it decides on the simulator's state at the tick."""

    def stats(self) -> ControllerStats:
        return ControllerStats(kicks=self.kicks)

    def _frame(self, q: np.ndarray, goal_dir: np.ndarray) -> Remap:
        if not self.symmetry:
            return unreduced_frame(q)
        return self._selector.choose(candidates(q), goal_dir)  # Eq. 10 by default

    def decide(self, step: Step, goal_dir: np.ndarray) -> Decision:
        return self.decide_on(step.truth, goal_dir)

    def decide_on(self, t: GroundTruth, goal_dir: np.ndarray) -> Decision:
        """``decide`` on the simulator's state ``t`` alone (all it reads of a step)."""
        if self.stall is not None:
            goal_dir = self.stall.direction(t.bottom_face, goal_dir)
        h = self._frame(t.node_pos_m, goal_dir)
        extra = extra_inputs(self.layout, h, t.node_pos_m, t.node_vel_m_s)
        y, u, targets = act(
            self.policy, h, t.rest_length_m, t.bar_omega_rad_s, goal_dir, self.b, extra
        )
        return Decision(h, y, u, targets)


def quickstep(
    u_bar: np.ndarray,
    bar_length_m: float,
    selection: SelectionRule | None = None,
    layout: int = 1,
) -> ReducedController:
    """QuickStep (paper Sec. 6.6): one constant reduced shape applied through H_j^-1 every tick,
    the frame j chosen by ``selection`` (default Eq. 10). ``layout``: the observation it records
    (a training run's first rollouts record the layout the run trains)."""
    u = np.asarray(u_bar, dtype=np.float64).copy()
    if u.shape != (ACT_DIM,):
        raise ValueError(f"QuickStep shape must have {ACT_DIM} values, got {u.shape}")
    return ReducedController(
        lambda y: u, bar_length_m, name="quickstep", selection=selection, layout=layout
    )


def load_quickstep(path: str, bar_length_m: float) -> ReducedController:
    """A QuickStep JSON (``toolchain quickstep``) as a controller, with its ``selection`` rule
    when it has one (``toolchain steer``)."""
    import json
    from pathlib import Path

    q = json.loads(Path(path).read_text())
    return quickstep(
        np.asarray(q["u_bar_b"]), bar_length_m, SelectionRule.from_dict(q.get("selection"))
    )


class ControllerSpec(ABC):
    """What crosses into a worker process to build a controller there (picklable, frozen).
    One per kind of controller, beside its class; ``build`` makes it in the worker's episode.
    ``as_tuple`` is the ``(kind, payload)`` form whose bytes a result's ``controller``
    fingerprint hashes (``toolchain.fingerprint``, ``docs/results.md``): it keeps the shape the
    committed results were fingerprinted with."""

    @abstractmethod
    def build(self, ep: Episode) -> Controller:
        """The controller, in the episode ``ep`` (its robot's bar length and bounds)."""

    @abstractmethod
    def as_tuple(self) -> tuple[str, object]:
        """``(kind, payload)``, the fingerprinted form."""


class SimulatorSpec(ControllerSpec):
    """A controller that decides on the simulator's state: a ``ReducedController``, which a
    stall rule (``WithStall``) or the planner (``toolchain.planner.PlannerSpec``) can wrap."""

    def build(self, ep: Episode) -> ReducedController:
        return self.reduced(ep.cfg.robot.b)

    @abstractmethod
    def reduced(self, bar_length_m: float) -> ReducedController:
        """The controller for a robot of bar length ``bar_length_m``."""


@dataclass(frozen=True, eq=False)
class QuickStepShape(SimulatorSpec):
    """QuickStep's shape ``u_bar`` ``[24]`` with Eq. 10 frames, recording observation layout
    ``layout`` (a training run's first rollouts)."""

    u_bar: np.ndarray
    layout: int = 1

    def reduced(self, bar_length_m: float) -> ReducedController:
        return quickstep(np.asarray(self.u_bar), bar_length_m, layout=self.layout)

    def as_tuple(self) -> tuple[str, object]:
        return ("quickstep" if self.layout == 1 else f"quickstep-v{self.layout}", self.u_bar)


@dataclass(frozen=True)
class QuickStepFile(SimulatorSpec):
    """A QuickStep JSON (``toolchain quickstep``), with its file's selection rule."""

    path: str

    def reduced(self, bar_length_m: float) -> ReducedController:
        return load_quickstep(self.path, bar_length_m)

    def as_tuple(self) -> tuple[str, object]:
        return ("quickstep-json", self.path)


@dataclass(frozen=True)
class OnnxPolicy(SimulatorSpec):
    """A policy's ONNX bytes (one network or an ensemble), its observation layout read from
    the model's input size; ``symmetry=False``: the unreduced frame of the ablation."""

    blob: bytes
    symmetry: bool = True

    def reduced(self, bar_length_m: float) -> ReducedController:
        from onboard.bundle import onnx_policy, policy_layout

        return ReducedController(
            onnx_policy(self.blob), bar_length_m, name="policy", symmetry=self.symmetry,
            layout=policy_layout(self.blob),
        )  # fmt: skip

    def as_tuple(self) -> tuple[str, object]:
        return ("onnx" if self.symmetry else "onnx-nosym", self.blob)


@dataclass(frozen=True)
class BundlePolicy(SimulatorSpec):
    """A bundle's policy on the simulator's state, with its manifest's selection and stall
    rules (the bundle on the robot's own sensing is ``toolchain.onboard_eval.OnboardSensing``)."""

    path: str

    def reduced(self, bar_length_m: float) -> ReducedController:
        from onboard.bundle import load_bundle

        bundle = load_bundle(self.path)
        return ReducedController(
            bundle.policy, bar_length_m, name=bundle.info.controller or "bundle",
            selection=bundle.selection, stall=bundle.stall,
        )  # fmt: skip

    def as_tuple(self) -> tuple[str, object]:
        return ("bundle", self.path)


@dataclass(frozen=True)
class WithStall(SimulatorSpec):
    """``inner`` with the stall rule ``rule`` above it (``onboard.robot.stall``), in place of
    any rule its bundle has."""

    rule: StallRule
    inner: SimulatorSpec

    def reduced(self, bar_length_m: float) -> ReducedController:
        ctrl = self.inner.reduced(bar_length_m)
        ctrl.set_stall(self.rule)
        return ctrl

    def as_tuple(self) -> tuple[str, object]:
        return ("stall", (self.rule.as_dict(), self.inner.as_tuple()))
