"""One GPS-SyNC iteration (Alg. 2): rollouts of the current policy with smooth noise -> symmetry
reduction -> class GMMs -> per-point LQG improvement -> (y, u*) pairs plus SameTri duplicates ->
supervised training of the MLP, warm-started."""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from onboard.constants import BAR_LENGTH_M
from onboard.robot.layout import (
    OBS_DIMS,
    build_observation,
    extra_inputs,
    rest_lengths_to_action,
)
from onboard.robot.remap import neighbor_tri, reduce_cables, restore_cables, same_tri, select
from onboard.schema import Count, NonNegInt, Positive
from sim.worldspec import WorldSpec
from toolchain.gps.cstep import (
    CStepConfig,
    Improvement,
    Labels,
    fit_class_gmms,
    improve,
    step_cost,
)
from toolchain.gps.policy_net import PolicyNet, TrainConfig, export_onnx, train
from toolchain.gps.reduce import SUBSPACES, Samples, ground_of, reduce_rollouts
from toolchain.pool import run_parallel
from toolchain.rollout import NOISE_AMPLITUDE_B, Rollout, collect
from toolchain.seeds import training_rollout
from toolchain.store import resolve

B = BAR_LENGTH_M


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


def _collect(
    ep: Any, spec: tuple[str, object], seed: int, steps: int, noise_b: float = NOISE_AMPLITUDE_B
) -> Rollout:
    from toolchain.onboard_eval import controller_for

    return collect(ep, controller_for(spec, ep), seed, steps, noise_b=noise_b)


def speed_to_goal(rollouts: list[Rollout], dt_s: float = 0.1) -> float:
    """Mean CoM speed toward the commanded direction over all steps, m/s (the rollouts' own
    exploration noise included)."""
    v = []
    for r in rollouts:
        com = r.node_pos.mean(axis=1)[:, :2]
        d = np.diff(com, axis=0)[: len(r.goal)] / dt_s
        g = r.goal[: len(d)]
        g = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
        v.append(np.sum(d * g, axis=1))
    return float(np.mean(np.concatenate(v))) if v else float("nan")


def duplicates(
    rollouts: list[Rollout],
    r_idx: np.ndarray,
    t_idx: np.ndarray,
    u_star: np.ndarray,
    precision: np.ndarray | None = None,
    same: bool = True,
    neighbor: bool = False,
    layout: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Each (y, u*) of rollout ``r_idx``'s step ``t_idx`` again in other frames (Eq. 14):
    ``duplicates_at`` on the recorded states."""
    at = [(rollouts[int(r)], int(t)) for r, t in zip(r_idx, t_idx, strict=True)]
    return duplicates_at(
        np.array([ro.node_pos[t] for ro, t in at]).reshape(-1, 12, 3),
        np.array([ro.node_vel[t] for ro, t in at]).reshape(-1, 12, 3),
        np.array([ro.rest[t] for ro, t in at]).reshape(-1, 24),
        np.array([ro.bar_omega[t] for ro, t in at]).reshape(-1, 6, 3),
        np.array([ro.goal[t] for ro, t in at]).reshape(-1, 2),
        u_star, precision, same, neighbor, layout,
    )  # fmt: skip


def duplicates_at(
    node_pos: np.ndarray,
    node_vel: np.ndarray,
    rest: np.ndarray,
    bar_omega: np.ndarray,
    goal: np.ndarray,
    u_star: np.ndarray,
    precision: np.ndarray | None = None,
    same: bool = True,
    neighbor: bool = False,
    layout: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Each (y, u*) of the states ``node_pos``... (``[m, ...]``; ``u_star`` in each state's
    Eq. 10 frame) again in other frames (Eq. 14): SameTri (the other frames of the same
    triangle) and/or NeighborTri (the frames of the neighbouring triangle nearest the CoM).
    ``precision`` ``[m, 24, 24]`` is relabelled with its action; ``layout``: the observation's
    (2 and 3: with each frame's extra inputs). Returns (y, u, precision)."""
    ys, us, ps = [], [], []
    order = np.arange(24)
    for i, (q, g, u) in enumerate(zip(node_pos, goal, u_star, strict=True)):
        h = select(q, g)
        phys = restore_cables(order, h)  # physical cable of each reduced slot
        frames = (same_tri(q, h) if same else ()) + (neighbor_tri(q, h) if neighbor else ())
        for h2 in frames:
            perm = reduce_cables(phys, h2)  # slot of u behind each slot of the duplicate
            extra = extra_inputs(layout, h2, q, node_vel[i])
            ys.append(build_observation(h2, rest[i], bar_omega[i], g, B, extra))
            us.append(u[perm])
            if precision is not None:
                ps.append(precision[i][np.ix_(perm, perm)])
    y = np.array(ys, dtype=np.float32).reshape(-1, OBS_DIMS[layout])
    return y, np.array(us).reshape(-1, 24), (np.array(ps).reshape(-1, 24, 24) if ps else None)


def label_pairs(
    lab: Labels, precision: np.ndarray | None, cfg: GpsConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The S-step pairs of the simulator C-step's trajectory labels (``cstep.Labels``): each
    reached state's observation in the frame the policy chooses there (Eq. 10) and the
    commanded targets written in that frame, with their start's ``precision`` ``[m, 24, 24]``
    (or None), plus the SameTri/NeighborTri duplicates."""
    ys, us = [], []
    for i in range(len(lab.point)):
        h = select(lab.node_pos[i], lab.goal[i])
        extra = extra_inputs(cfg.observation_layout, h, lab.node_pos[i], lab.node_vel[i])
        ys.append(build_observation(h, lab.rest[i], lab.bar_omega[i], lab.goal[i], B, extra))
        us.append(rest_lengths_to_action(lab.target_m[i], h, B))
    y = np.array(ys, dtype=np.float32).reshape(-1, OBS_DIMS[cfg.observation_layout])
    u = np.array(us).reshape(-1, 24)
    # an isotropic precision is the same in every frame
    lam = None if precision is None else precision[lab.point]
    if (cfg.same_tri or cfg.neighbor_tri) and cfg.symmetry and len(u):
        y2, u2, lam2 = duplicates_at(
            lab.node_pos, lab.node_vel, lab.rest, lab.bar_omega, lab.goal, u, lam,
            same=cfg.same_tri, neighbor=cfg.neighbor_tri, layout=cfg.observation_layout,
        )  # fmt: skip
        y, u = np.concatenate([y, y2]), np.concatenate([u, u2])
        if lam is not None and lam2 is not None:
            lam = np.concatenate([lam, lam2])
    return y, u, lam


def to_observed_frames(
    y: np.ndarray,
    u: np.ndarray,
    lam: np.ndarray | None,
    perm: np.ndarray,
    observed: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, float]:
    """The S-step pairs of onboard-sensing rollouts: keep the points where the policy saw an
    observation, and write each improved action ``u`` ``[m, 24]`` (and its precision
    ``[m, 24, 24]``) in the observation's frame with ``perm`` ``[m, 24]``
    (``Samples.obs_perm``). Returns (y, u, precision, how many pairs changed frame)."""
    keep = np.asarray(observed, dtype=bool)
    y, u, perm = y[keep], u[keep], perm[keep]
    moved = float(np.sum(np.any(perm != np.arange(perm.shape[1]), axis=1)))
    u = np.take_along_axis(u, perm, axis=1)
    if lam is not None:
        lam = lam[keep]
        lam = lam[np.arange(len(lam))[:, None, None], perm[:, :, None], perm[:, None, :]]
    return y, u, lam, moved


def blend_weights(net: PolicyNet, before: dict[str, Any], alpha: float) -> None:
    """Move ``net`` back toward the weights ``before`` it was trained: old + alpha (new - old).
    The input normalisation (buffers fixed at the first iteration) is unchanged."""
    import torch

    with torch.no_grad():
        for name, p in net.named_parameters():
            p.copy_(before[name] + alpha * (p - before[name]))


@dataclass(frozen=True)
class GpsState:
    """What one iteration hands the next, apart from the network (``run.py`` saves it in the
    checkpoint): its rollouts' cost, its C-step's predictions and the KL step it used (for
    ``adapt_step``), and the median LQG dual variable (where the next search starts)."""

    sample_cost: float
    predicted_cost_sampling: float | None = None
    predicted_cost_new: float | None = None
    step_kl: float | None = None
    eta_median: float = 0.03

    @classmethod
    def after(cls, metrics: dict[str, Any]) -> GpsState:
        """The state an iteration's metrics line records (checkpoints before the state was
        kept: ``run.py`` resumes them from their last line)."""

        def opt(k: str) -> float | None:
            return float(metrics[k]) if k in metrics else None

        return cls(
            sample_cost=float(metrics["sample_cost"]),
            predicted_cost_sampling=opt("predicted_cost_sampling"),
            predicted_cost_new=opt("predicted_cost_new"),
            step_kl=opt("step_kl"),
            eta_median=float(metrics.get("eta_median", 0.03)),
        )

    def as_dict(self) -> dict[str, float | None]:
        return dataclasses.asdict(self)


def adapted_step(prev: GpsState | None, cost: float, cfg: GpsConfig) -> float:
    """The KL step for this iteration. Fixed, or adapted as guided policy search does (Levine
    and Abbeel 2014): the last C-step predicted a relative improvement (its local models'
    expected cost under the sampling and the improved policies); the rollouts of the improved
    policy show the actual one; the step is multiplied by pred / (2 (pred - actual)), clipped to
    [0.5, 2] per iteration and to [step_kl_min, step_kl_max]."""
    base = cfg.cstep.step_kl
    if not cfg.adapt_step or prev is None or prev.predicted_cost_sampling is None:
        return base
    pcs, pcn = prev.predicted_cost_sampling, prev.predicted_cost_new
    assert pcn is not None
    pred = (pcs - pcn) / max(pcs, 1e-9)
    actual = (prev.sample_cost - cost) / max(prev.sample_cost, 1e-9)
    mult = float(np.clip(pred / (2.0 * max(1e-4, pred - actual)), 0.5, 2.0))
    last = prev.step_kl if prev.step_kl is not None else base
    return float(np.clip(last * mult, cfg.step_kl_min, cfg.step_kl_max))


def s_step_pairs(
    rollouts: list[Rollout], samples: Samples, imp: Improvement, cfg: GpsConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, float]:
    """The S-step's training pairs from a C-step's improvement ``imp`` (``cstep.Improvement``)
    of ``samples`` (``reduce.Samples`` of ``rollouts``): each start's observation and improved
    action, with its normalised precision (``s_step_weighting = "precision"``), written in the
    frame the policy saw, plus the SameTri/NeighborTri duplicates. Returns (y, u, precision or
    None, how many pairs onboard sensing saw in another frame)."""
    idx, u_star = imp.starts, imp.u_star
    y, u = samples.obs[idx], u_star
    lam = None
    if cfg.s_step_weighting == "precision":  # normalised: a mean eigenvalue of 1
        lam = imp.precision / np.mean(np.trace(imp.precision, axis1=1, axis2=2) / 24.0)
    if imp.labels is not None:  # the simulator C-step's trajectory labels (true state)
        y, u, lam = label_pairs(imp.labels, lam, cfg)
        return y, u, lam, 0.0
    onboard_pairs = 0.0
    if samples.obs_perm is not None and samples.observed is not None and len(idx):
        # the S-step maps what the service saw to the improved action, written in the frame
        # the service chose (the same physical cables as the C-step's action in the true frame)
        y, u, lam_fit, onboard_pairs = to_observed_frames(
            y, u, lam, samples.obs_perm[idx], samples.observed[idx]
        )
    else:
        lam_fit = lam
    if (cfg.same_tri or cfg.neighbor_tri) and cfg.symmetry and len(idx):
        y2, u2, lam2 = duplicates(
            rollouts, samples.rollout[idx], samples.step[idx], u_star, lam,
            same=cfg.same_tri, neighbor=cfg.neighbor_tri, layout=cfg.observation_layout,
        )  # fmt: skip
        # (in the true state's frames: the other frames of the true bottom triangle)
        y, u = np.concatenate([y, y2]), np.concatenate([u, u2])
        if lam_fit is not None and lam2 is not None:
            lam_fit = np.concatenate([lam_fit, lam2])
    return y, u, lam_fit, onboard_pairs


def s_step(
    net: PolicyNet | None,
    y: np.ndarray,
    u: np.ndarray,
    lam: np.ndarray | None,
    cfg: GpsConfig,
    it: int,
) -> tuple[PolicyNet, list[float]]:
    """Fit ``net`` (None: a new network, normalised on ``y``, which is not blended) to the
    pairs, warm-started, then blend it back toward the weights it started from
    (``s_step_blend``). Returns the network and the loss of each epoch."""
    before = None
    if net is not None and cfg.s_step_blend < 1:
        before = {k: v.detach().clone() for k, v in net.named_parameters()}
    if net is None:
        import torch

        torch.manual_seed(cfg.seed)  # the initial weights: a resumed run repeats them
        net = PolicyNet(OBS_DIMS[cfg.observation_layout])
        net.set_normalisation(y)
    elif net.fresh_inputs:  # inputs added to a trained network: normalise them on these pairs
        net.set_normalisation(y, net.fresh_inputs)
    losses = train(
        net, y, u, lam, cfg=TrainConfig(epochs=cfg.epochs, lr=cfg.lr, seed=cfg.seed + it)
    )
    if before is not None:
        blend_weights(net, before, cfg.s_step_blend)
    return net, losses


def iteration(
    world: WorldSpec,
    net: PolicyNet | None,
    it: int,
    cfg: GpsConfig,
    workers: int | None = None,
    prev: GpsState | None = None,
) -> tuple[PolicyNet, dict[str, float]]:
    """One iteration; ``workers`` processes for the rollouts and the C-step's LQG problems;
    ``prev``: what the last iteration handed on (where the KL-weight search starts, and the
    adapted KL step). Its own is ``GpsState.after`` its metrics."""
    from toolchain.pool import default_workers

    t0 = time.perf_counter()
    spec: tuple[str, object]
    if net is None:
        # the shape only, with Eq. 10 frames (not the file's steering rule): the samples are
        # reduced in Eq. 10 frames and must match the frames the rollouts used
        spec = (
            "quickstep" if cfg.observation_layout == 1 else f"quickstep-v{cfg.observation_layout}",
            np.asarray(json.loads(resolve(cfg.init_quickstep).read_text())["u_bar_b"])
            if cfg.init_quickstep
            else np.full(24, cfg.initial_shape_b),
        )
    elif cfg.rollout_sensing == "onboard":
        spec = ("onboard-onnx", (cfg.onboard_bundle, export_onnx(net)))
    else:
        spec = ("onnx" if cfg.symmetry else "onnx-nosym", export_onnx(net))
    seeds = [training_rollout(cfg.seed, it, i) for i in range(cfg.rollouts)]
    clean = cfg.rollouts - cfg.clean_rollouts  # rollouts from here on run without noise
    jobs = [
        (spec, s, cfg.steps, 0.0 if i >= clean else NOISE_AMPLITUDE_B) for i, s in enumerate(seeds)
    ]
    sim_c = cfg.cstep.method == "sim"
    if sim_c:  # the simulator C-step restores the state before each step
        from toolchain.gps.sim_cstep import collect_with_states

        got = list(run_parallel(world, collect_with_states, jobs, workers))
        rollouts, states = [r for r, _ in got], [st for _, st in got]
    else:
        rollouts = list(run_parallel(world, _collect, jobs, workers))
    t1 = time.perf_counter()
    # the first rollouts come from QuickStep, which always uses the selection
    samples = reduce_rollouts(
        rollouts,
        cfg.subspace,
        cfg.symmetry,
        behaviour_symmetric=net is None or cfg.symmetry,
        ground=ground_of(world, cfg.subspace),
    )
    cost = float(step_cost(samples.x_next, samples.goal, cfg.cstep).mean())
    ccfg = dataclasses.replace(cfg.cstep, step_kl=adapted_step(prev, cost, cfg))
    if sim_c:
        from toolchain.gps.sim_cstep import improve_in_sim

        t_gmm = time.perf_counter()  # no models to fit
        imp, _ = improve_in_sim(
            world, rollouts, states, samples, ccfg, cfg.max_points or None,
            workers or default_workers(),
        )  # fmt: skip
    else:
        gmms = fit_class_gmms(samples, ccfg)
        t_gmm = time.perf_counter()
        imp = improve(
            samples,
            gmms,
            ccfg,
            max_points=cfg.max_points or None,
            workers=workers or default_workers(),
            eta0=prev.eta_median if prev else 0.03,
        )
    stats = imp.stats
    t2 = time.perf_counter()
    y, u, lam_fit, onboard_pairs = s_step_pairs(rollouts, samples, imp, cfg)
    net, losses = s_step(net, y, u, lam_fit, cfg, it)
    t3 = time.perf_counter()
    metrics = {
        "iteration": it,
        "sample_cost": cost,
        "samples": float(len(samples.x)),
        "speed_to_goal_cm_s": 100.0 * speed_to_goal(rollouts),
        "pairs": float(len(y)),
        "pairs_reframed": onboard_pairs,  # onboard sensing: pairs the service saw in another frame
        "s_step_loss": losses[-1],
        "rollout_s": t1 - t0,
        "c_step_s": t2 - t1,
        "c_step_gmm_s": t_gmm - t1,  # reduction, cost and the class GMMs; the rest is the LQG
        "s_step_s": t3 - t2,
        **stats,
    }
    return net, metrics
