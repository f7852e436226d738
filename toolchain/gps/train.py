"""One GPS-SyNC iteration (Alg. 2): rollouts of the current policy with smooth noise -> symmetry
reduction -> class GMMs -> per-point LQG improvement -> (y, u*) pairs plus SameTri duplicates ->
supervised training of the MLP, warm-started."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from onboard.robot.layout import build_observation
from onboard.robot.remap import reduce_cables, restore_cables, same_tri, select
from toolchain.controllers import from_spec
from toolchain.gps.cstep import CStepConfig, fit_class_gmms, improve, step_cost
from toolchain.gps.policy_net import PolicyNet, TrainConfig, export_onnx, train
from toolchain.gps.reduce import reduce_rollouts
from toolchain.pool import WorldSpec, run_parallel
from toolchain.rollout import Rollout, collect

B = 1.94


@dataclass(frozen=True)
class GpsConfig:
    rollouts: int = 100
    steps: int = 250
    subspace: str = "bottom3"
    same_tri: bool = True
    epochs: int = 40
    seed: int = 0
    initial_shape_b: float = 0.55
    cstep: CStepConfig = field(default_factory=CStepConfig)


def _collect(ep: Any, spec: tuple[str, object], seed: int, steps: int) -> Rollout:
    return collect(ep, from_spec(spec, ep.cfg.robot.b), seed, steps)


def duplicates(
    rollouts: list[Rollout], r_idx: np.ndarray, t_idx: np.ndarray, u_star: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """SameTri duplication (Eq. 14): each (y, u*) again in the other frames of the same triangle."""
    ys, us = [], []
    for r, t, u in zip(r_idx, t_idx, u_star, strict=True):
        ro = rollouts[int(r)]
        q, g = ro.node_pos[t], ro.goal[t]
        h = select(q, g)
        phys = restore_cables(u, h)
        for h2 in same_tri(q, h):
            ys.append(build_observation(h2, ro.rest[t], ro.bar_omega[t], g, B))
            us.append(reduce_cables(phys, h2))
    return np.array(ys, dtype=np.float32).reshape(-1, 45), np.array(us).reshape(-1, 24)


def iteration(
    world: WorldSpec, net: PolicyNet | None, it: int, cfg: GpsConfig, workers: int | None = None
) -> tuple[PolicyNet, dict[str, float]]:
    t0 = time.perf_counter()
    spec: tuple[str, object]
    if net is None:
        spec = ("quickstep", np.full(24, cfg.initial_shape_b))
    else:
        spec = ("onnx", export_onnx(net))
    seeds = [10_000_000 + 100_000 * cfg.seed + 1000 * it + i for i in range(cfg.rollouts)]
    rollouts = list(run_parallel(world, _collect, [(spec, s, cfg.steps) for s in seeds], workers))
    t1 = time.perf_counter()
    samples = reduce_rollouts(rollouts, cfg.subspace)
    cost = float(step_cost(samples.x_next, samples.goal, cfg.cstep).mean())
    gmms = fit_class_gmms(samples, cfg.cstep)
    idx, u_star, stats = improve(samples, gmms, cfg.cstep)
    t2 = time.perf_counter()
    y, u = samples.obs[idx], u_star
    if cfg.same_tri and len(idx):
        y2, u2 = duplicates(rollouts, samples.rollout[idx], samples.step[idx], u_star)
        y, u = np.concatenate([y, y2]), np.concatenate([u, u2])
    if net is None:
        net = PolicyNet()
        net.set_normalisation(y)
    losses = train(net, y, u, cfg=TrainConfig(epochs=cfg.epochs, seed=cfg.seed + it))
    t3 = time.perf_counter()
    metrics = {
        "iteration": it,
        "sample_cost": cost,
        "pairs": float(len(y)),
        "s_step_loss": losses[-1],
        "rollout_s": t1 - t0,
        "c_step_s": t2 - t1,
        "s_step_s": t3 - t2,
        **stats,
    }
    return net, metrics
