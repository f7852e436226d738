"""One GPS-SyNC iteration (Alg. 2): rollouts of the current policy with smooth noise -> symmetry
reduction -> class GMMs -> per-point LQG improvement -> (y, u*) pairs plus SameTri duplicates ->
supervised training of the MLP, warm-started."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.robot.layout import OBS_DIMS
from sim.physics.worldspec import WorldSpec
from toolchain.controllers import ControllerSpec, OnnxPolicy, QuickStepShape
from toolchain.gps.config import GpsConfig
from toolchain.gps.cstep import fit_class_gmms, improve, step_cost
from toolchain.gps.pairs import s_step_pairs
from toolchain.gps.policy_net import PolicyNet, TrainConfig, export_onnx, train
from toolchain.gps.reduce import ground_of, reduce_rollouts
from toolchain.onboard_eval import OnboardPolicy
from toolchain.pool import run_parallel
from toolchain.rollout import NOISE_AMPLITUDE_B, Rollout, collect
from toolchain.seeds import training_rollout
from toolchain.store import resolve


def _collect(
    ep: Any, spec: ControllerSpec, seed: int, steps: int, noise_b: float = NOISE_AMPLITUDE_B
) -> Rollout:
    return collect(ep, spec.build(ep), seed, steps, noise_b=noise_b)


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


def rollout_spec(net: PolicyNet | None, cfg: GpsConfig) -> ControllerSpec:
    """The controller an iteration's rollouts run: the first iteration's QuickStep shape, else
    the network, on the true state or behind the onboard bundle's classifier."""
    if net is None:
        # the shape only, with Eq. 10 frames (not the file's steering rule): the samples are
        # reduced in Eq. 10 frames and must match the frames the rollouts used
        return QuickStepShape(
            np.asarray(json.loads(resolve(cfg.init_quickstep).read_text())["u_bar_b"])
            if cfg.init_quickstep
            else np.full(24, cfg.initial_shape_b),
            layout=cfg.observation_layout,
        )
    if cfg.rollout_sensing == "onboard":
        return OnboardPolicy(str(cfg.onboard_bundle), export_onnx(net))
    return OnnxPolicy(export_onnx(net), symmetry=cfg.symmetry)


def _iteration_rollouts(
    world: WorldSpec,
    net: PolicyNet | None,
    it: int,
    cfg: GpsConfig,
    workers: int | None,
    with_states: bool,
) -> tuple[list[Rollout], list[Any]]:
    """The iteration's rollouts of the current policy (the last ``clean_rollouts`` without
    noise), and, ``with_states`` (the simulator C-step restores the state before each step),
    each step's simulator state."""
    spec = rollout_spec(net, cfg)
    seeds = [training_rollout(cfg.seed, it, i) for i in range(cfg.rollouts)]
    clean = cfg.rollouts - cfg.clean_rollouts  # rollouts from here on run without noise
    jobs = [
        (spec, s, cfg.steps, 0.0 if i >= clean else NOISE_AMPLITUDE_B) for i, s in enumerate(seeds)
    ]
    if with_states:
        from toolchain.gps.sim_cstep import collect_with_states

        got = list(run_parallel(world, collect_with_states, jobs, workers))
        return [r for r, _ in got], [st for _, st in got]
    return list(run_parallel(world, _collect, jobs, workers)), []


def iteration(
    world: WorldSpec,
    net: PolicyNet | None,
    it: int,
    cfg: GpsConfig,
    workers: int | None = None,
    prev: GpsState | None = None,
    on_phase: Callable[[str], object] | None = None,
) -> tuple[PolicyNet, dict[str, float]]:
    """One iteration; ``workers`` processes for the rollouts and the C-step's LQG problems;
    ``prev``: what the last iteration handed on (where the KL-weight search starts, and the
    adapted KL step). Its own is ``GpsState.after`` its metrics. ``on_phase(name)`` as each
    phase starts (rollouts, C-step, S-step: the progress line)."""
    from toolchain.pool import default_workers

    phase = on_phase or (lambda _name: None)
    phase("rollouts")
    t0 = time.perf_counter()
    sim_c = cfg.cstep.method == "sim"
    rollouts, states = _iteration_rollouts(world, net, it, cfg, workers, with_states=sim_c)
    t1 = time.perf_counter()
    phase("C-step")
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
    phase("S-step")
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
