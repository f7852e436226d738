"""One GPS-SyNC iteration (Alg. 2): rollouts of the current policy with smooth noise -> symmetry
reduction -> class GMMs -> per-point LQG improvement -> (y, u*) pairs plus SameTri duplicates ->
supervised training of the MLP, warm-started."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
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
    symmetry: bool = True  # False: the ablation of Sec. 6.5 (unreduced frame, no duplicates)
    epochs: int = 40
    seed: int = 0
    initial_shape_b: float = 0.55
    init_quickstep: str = ""  # QuickStep JSON to start from (the first rollouts), else the constant
    max_points: int | None = 1500  # C-step start points per iteration (0 or None: all)
    lr: float = 1e-3
    cstep: CStepConfig = field(default_factory=CStepConfig)


def _collect(ep: Any, spec: tuple[str, object], seed: int, steps: int) -> Rollout:
    return collect(ep, from_spec(spec, ep.cfg.robot.b), seed, steps)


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
    world: WorldSpec,
    net: PolicyNet | None,
    it: int,
    cfg: GpsConfig,
    workers: int | None = None,
    eta0: float = 0.03,
) -> tuple[PolicyNet, dict[str, float]]:
    """One iteration; ``workers`` processes for the rollouts and the C-step's LQG problems;
    ``eta0``: where the C-step's KL-weight search starts (the last iteration's median)."""
    from toolchain.pool import default_workers

    t0 = time.perf_counter()
    spec: tuple[str, object]
    if net is None:
        # the shape only, with Eq. 10 frames (not the file's steering rule): the samples are
        # reduced in Eq. 10 frames and must match the frames the rollouts used
        spec = (
            "quickstep",
            np.asarray(json.loads(Path(cfg.init_quickstep).read_text())["u_bar_b"])
            if cfg.init_quickstep
            else np.full(24, cfg.initial_shape_b),
        )
    else:
        spec = ("onnx" if cfg.symmetry else "onnx-nosym", export_onnx(net))
    seeds = [10_000_000 + 100_000 * cfg.seed + 1000 * it + i for i in range(cfg.rollouts)]
    rollouts = list(run_parallel(world, _collect, [(spec, s, cfg.steps) for s in seeds], workers))
    t1 = time.perf_counter()
    # the first rollouts come from QuickStep, which always uses the selection
    samples = reduce_rollouts(
        rollouts, cfg.subspace, cfg.symmetry, behaviour_symmetric=net is None or cfg.symmetry
    )
    cost = float(step_cost(samples.x_next, samples.goal, cfg.cstep).mean())
    gmms = fit_class_gmms(samples, cfg.cstep)
    t_gmm = time.perf_counter()
    idx, u_star, stats = improve(
        samples,
        gmms,
        cfg.cstep,
        max_points=cfg.max_points or None,
        workers=workers or default_workers(),
        eta0=eta0,
    )
    t2 = time.perf_counter()
    y, u = samples.obs[idx], u_star
    if cfg.same_tri and cfg.symmetry and len(idx):
        y2, u2 = duplicates(rollouts, samples.rollout[idx], samples.step[idx], u_star)
        y, u = np.concatenate([y, y2]), np.concatenate([u, u2])
    if net is None:
        import torch

        torch.manual_seed(cfg.seed)  # the initial weights: a resumed run repeats them
        net = PolicyNet()
        net.set_normalisation(y)
    losses = train(net, y, u, cfg=TrainConfig(epochs=cfg.epochs, lr=cfg.lr, seed=cfg.seed + it))
    t3 = time.perf_counter()
    metrics = {
        "iteration": it,
        "sample_cost": cost,
        "samples": float(len(samples.x)),
        "speed_to_goal_cm_s": 100.0 * speed_to_goal(rollouts),
        "pairs": float(len(y)),
        "s_step_loss": losses[-1],
        "rollout_s": t1 - t0,
        "c_step_s": t2 - t1,
        "c_step_gmm_s": t_gmm - t1,  # reduction, cost and the class GMMs; the rest is the LQG
        "s_step_s": t3 - t2,
        **stats,
    }
    return net, metrics
