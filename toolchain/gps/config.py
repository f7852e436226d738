"""A GPS-SyNC run's algorithm settings (the ``[gps]``-level keys of a training TOML and its
``[cstep]`` table; ``docs/training.md``, "Config")."""

from __future__ import annotations

from dataclasses import dataclass, field

from onboard.robot.layout import OBS_DIMS
from onboard.schema import Count, NonNegInt, Positive
from toolchain.gps.cstep import CStepConfig
from toolchain.gps.reduce import SUBSPACES


@dataclass(frozen=True)
class GpsConfig:
    rollouts: Count = 100
    steps: Count = 250
    subspace: str = "bottom3"
    same_tri: bool = True
    symmetry: bool = True  # False: the ablation of Sec. 6.5 (unreduced frame, no duplicates)
    epochs: Count = 40
    seed: NonNegInt = 0
    initial_shape_b: Positive = 0.55
    # the first rollouts' QuickStep shape (quickstep:NAME or a JSON path), else the constant
    init_quickstep: str = ""
    max_points: NonNegInt | None = 1500  # C-step start points per iteration (0 or None: all)
    lr: Positive = 1e-3
    neighbor_tri: bool = False  # NeighborTri duplication too (Sec. 5.3, Eq. 14)
    s_step_weighting: str = "none"  # "precision": the S-step loss weighted by Sigma_pi^-1
    # adapt the C-step's KL step from iteration to iteration (predicted vs actual improvement)
    adapt_step: bool = False
    step_kl_min: Positive = 0.25
    step_kl_max: Positive = 16.0
    # what the rollouts' policy sees: "true" (the simulator's state and frame) or
    # "onboard" (the service's estimation path, toolchain.onboard_eval, with the classifier of
    # ``onboard_bundle``); the C-step always uses the true state
    rollout_sensing: str = "true"
    onboard_bundle: str = "models/gps-sync-flat-normal"
    # start from another run's network instead of QuickStep's rollouts: run:ID (its checkpoint.pt),
    # run:ID@N (iteration N's policy-NNN.onnx) or a path (toolchain.store)
    init_checkpoint: str = ""
    # a trust region on the S-step in weight space: the new weights are
    # old + s_step_blend (trained - old); 1 keeps the trained network (the Fast policies
    # swing between iterations, and the weight average of a run's iterations rolled best)
    s_step_blend: float = 1.0
    # how many of an iteration's rollouts (the last ones) run without exploration noise, as an
    # evaluation trial does, so that the states a noise-free trial reaches (a stall on a face,
    # results/ablation/README.md) reach the C-step too
    clean_rollouts: NonNegInt = 0
    # the policy's observation layout (docs/layout.md): 1, the paper's; 2 adds the support tilt,
    # 3 the C-step's own state (a diagnostic; simulator only: the onboard service runs layout 1).
    # A run that starts from a layout 1 network gets the new inputs with zero weights, so it
    # starts as the same policy
    observation_layout: int = 1
    cstep: CStepConfig = field(default_factory=CStepConfig)

    def __post_init__(self) -> None:
        if self.subspace not in SUBSPACES:
            raise ValueError(f"subspace must be one of {SUBSPACES}, got {self.subspace!r}")
        if self.s_step_weighting not in ("none", "precision"):
            raise ValueError("s_step_weighting must be 'none' or 'precision'")
        if self.rollout_sensing not in ("true", "onboard"):
            raise ValueError("rollout_sensing must be 'true' or 'onboard'")
        if not 0.0 < self.s_step_blend <= 1.0:
            raise ValueError("s_step_blend must be in (0, 1]")
        if self.clean_rollouts > self.rollouts:
            raise ValueError("clean_rollouts must not exceed rollouts")
        if self.rollout_sensing == "onboard" and not self.symmetry:
            raise ValueError("rollout_sensing = 'onboard' needs the symmetry reduction")
        if self.observation_layout not in OBS_DIMS:
            raise ValueError(f"observation_layout must be one of {sorted(OBS_DIMS)}")
        if self.observation_layout != 1 and (self.rollout_sensing != "true" or not self.symmetry):
            raise ValueError(
                "observation_layout 2 or 3 runs on the true state with the symmetry reduction only"
            )
        if self.cstep.method == "sim" and (self.rollout_sensing != "true" or not self.symmetry):
            raise ValueError(
                "cstep.method = 'sim' runs on the true state with the symmetry reduction only"
            )
