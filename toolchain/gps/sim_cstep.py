"""The C-step with the simulator as its model (``cstep.method = "sim"``; beyond the paper).

The paper's C-step (Alg. 2, lines 4-9; ``toolchain.gps.cstep``) fits linear-Gaussian local models
and improves each start point's controller under them, a method that needs no access to the
dynamics. In simulation we have that access: the simulator restores a state exactly up to
Bullet's contact manifolds (``Physics.restore``). This C-step improves every start point's action
sequence over the ``t_sub`` window by sampling-based trajectory optimisation from the restored
state, so every improvement it reports is one the simulator gave:

1. the rollouts keep the simulator's whole state before every control step
   (``collect_with_states``);
2. from each start point's state, ``sim_iterations`` rounds of ``sim_samples`` sequences
   ``u + eps`` around the current mean (the first round's mean: the recorded actions, the
   policy plus its exploration noise, what the LQG C-step's KL is measured to), ``eps`` smooth
   Gaussian noise of ``sim_std_b`` (the rollouts' noise shape, ``toolchain.rollout``), each
   run in the simulator for its Eq. 15 cost per step in the recorded trajectory's frames (the
   C-step's own measure, as ``toolchain.research.realise`` measures the LQG C-step);
3. the new mean is the cost-weighted average ``sum w_k u_k``, ``w_k ~ exp(-J_k / lambda)``,
   with the temperature ``lambda`` set so that the weights' KL divergence from the uniform
   weights is ``sim_kl`` nats (a trust region on the step, as relative entropy policy search
   bounds it; ``sim_kl`` <= log(sim_samples)); the new mean is run as well;
4. the improved sequence is the cheapest sequence run (the recorded one included, so no start
   point gets worse), and its first action is the start point's S-step target ``u*``.

The S-step is the one of the LQG C-step (``toolchain.gps.train``): each start's observation
paired with ``u*``, with SameTri duplicates; its precision is isotropic, ``I / sim_std_b^2``.

Budget per start point: ``1 + sim_iterations (sim_samples + 1)`` runs of ``t_sub`` control steps
and as many restores; the statistics count them (``sim_runs``, ``sim_steps``,
``simulated_s``) next to the wall time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.constants import REST_MAX_B, REST_MIN_B
from onboard.robot.layout import action_to_rest_lengths
from sim.physics.errors import SimulationDiverged
from toolchain.controllers import Controller, ControllerSpec, ControllerStats, Decision, frame
from toolchain.gps.cstep import CStepConfig, Improvement, Labels, pick_starts, step_cost
from toolchain.gps.reduce import Samples
from toolchain.gps.sampling import kl_weights
from toolchain.rollout import Rollout, collect, smooth_noise

CONTROL_DT_S = 0.1  # one control step (10 Hz)
# A restore gives the world a fresh Bullet collision detector, and dartpy 6.20 does not give the
# old one's memory back: 18 MB a restore on the Rough mesh (measured 2026-12-22, 100 restores
# 1,812 MB), 630 MB a start point with the defaults. The workers are replaced after this many
# start points (their world built again, a few seconds): two stay within about 10 GB.
STARTS_PER_WORKER = 8


class Snapshotting:
    """A controller (``toolchain.controllers.Controller``) that keeps the simulator's state
    before each of ``inner``'s decisions."""

    def __init__(self, inner: Controller, physics: Any) -> None:
        self.inner, self.physics = inner, physics
        self.sensor_periods, self.layout = inner.sensor_periods, inner.layout
        self.states: list[np.ndarray] = []

    def reset(self) -> None:
        self.inner.reset()
        self.states.clear()

    def sense(self, step: Any) -> None:
        self.inner.sense(step)

    def decide(self, step: Any, goal_dir: np.ndarray) -> Decision:
        self.states.append(self.physics.snapshot())
        return self.inner.decide(step, goal_dir)

    def stats(self) -> ControllerStats:
        return self.inner.stats()


def collect_with_states(
    ep: Any, spec: ControllerSpec, seed: int, steps: int, noise_b: float
) -> tuple[Rollout, np.ndarray]:
    """A rollout of the controller ``spec`` and the simulator's state before each of its steps
    (``[steps, S]``)."""
    ctrl = Snapshotting(spec.build(ep), ep.physics)
    r = collect(ep, ctrl, seed, steps, noise_b=noise_b)
    return r, np.array(ctrl.states[: r.steps])


@dataclass(frozen=True, eq=False)
class SimJob:
    """One start point's window, picklable for a worker."""

    state: np.ndarray  # the simulator's state at the start
    node_pos: np.ndarray  # [T + 1, 12, 3] recorded (the recorded frames)
    goal: np.ndarray  # [T + 1, 2] recorded world commanded direction
    action: np.ndarray  # [T, 24] recorded (policy + noise), reduced, units of b
    cfg: CStepConfig
    seed: int


@dataclass(frozen=True, eq=False)
class SimResult:
    sequence: np.ndarray  # [T, 24] the improved (cheapest run) sequence
    cost_recorded: float  # Eq. 15 cost per step of the recorded actions, run from the state
    cost_improved: float  # ... of ``sequence``
    runs: int
    steps: int
    diverged: int
    labels: dict[str, np.ndarray] | None = None  # ``sim_labels = "trajectory"``: label_run's


def sequence_cost(ep: Any, job: SimJob, frames: list[Any], actions: np.ndarray) -> float:
    """Eq. 15 cost per step of ``actions`` ``[T, 24]`` run from the job's restored state, each
    step's action and cost in the recorded frame of that step (inf: the simulation diverged)."""
    ph, b = ep.physics, ep.cfg.robot.b
    ph.restore(job.state)
    total = 0.0
    for t, u in enumerate(actions):
        try:
            ph.step(action_to_rest_lengths(u, frames[t], b))
        except SimulationDiverged:
            return float("inf")
        v = ph.nodes()[1]
        com = (frames[t + 1].A @ v.mean(axis=0))[None]
        g = frames[t].reduce_direction(job.goal[t])[None]
        total += float(step_cost(com, g, job.cfg)[0])
    return total / len(actions)


# ``cstep.Labels``' fields but ``point``, in the order label_run records them, each one's shape
LABEL_FIELDS = {"node_pos": (12, 3), "node_vel": (12, 3), "rest": (24,), "bar_omega": (6, 3),
                "goal": (2,), "target_m": (24,)}  # fmt: skip


def label_run(
    ep: Any, job: SimJob, frames: list[Any], actions: np.ndarray
) -> dict[str, np.ndarray]:
    """``actions`` run again from the job's restored state, keeping before each step what the
    policy's observation needs (``cstep.Labels``' fields but ``point``) and the physical targets
    commanded; the steps up to a divergence."""
    ph, b = ep.physics, ep.cfg.robot.b
    ph.restore(job.state)
    keep: dict[str, list[np.ndarray]] = {k: [] for k in LABEL_FIELDS}
    for t, u in enumerate(actions):
        q, v = ph.nodes()
        target = action_to_rest_lengths(u, frames[t], b)
        got = (q, v, ph.rest_m.copy(), ph.generalized()[1].reshape(6, 6)[:, :3], job.goal[t],
               target)  # fmt: skip
        try:
            ph.step(target)
        except SimulationDiverged:
            break
        for k, x in zip(LABEL_FIELDS, got, strict=True):
            keep[k].append(np.array(x, dtype=np.float64))
    n = len(keep["node_pos"])
    return {k: np.array(keep[k]).reshape(n, *shape) for k, shape in LABEL_FIELDS.items()}


def optimise(ep: Any, job: SimJob) -> SimResult:
    """The sampling-based improvement of one start point's window (module docstring)."""
    cfg = job.cfg
    frames = [frame(job.node_pos[t], job.goal[t]) for t in range(len(job.node_pos))]
    T = len(job.action)
    rng = np.random.default_rng([job.seed, 11])
    mean = np.clip(job.action, REST_MIN_B, REST_MAX_B)
    recorded = sequence_cost(ep, job, frames, mean)
    best, best_cost = mean, recorded
    runs, diverged = 1, int(not np.isfinite(recorded))
    for _ in range(cfg.sim_iterations):
        eps = np.stack(
            [smooth_noise(rng, T, 24, cfg.sim_std_b, cfg.sim_smooth_steps) for _ in
             range(cfg.sim_samples)]
        )  # fmt: skip
        seqs = np.clip(mean[None] + eps, REST_MIN_B, REST_MAX_B)
        cost = np.array([sequence_cost(ep, job, frames, s) for s in seqs])
        w = kl_weights(cost, cfg.sim_kl)
        runs += len(seqs)
        diverged += int((~np.isfinite(cost)).sum())
        k = int(np.argmin(cost))
        if cost[k] < best_cost:
            best, best_cost = seqs[k], float(cost[k])
        if not w.any():
            continue
        mean = np.einsum("k,kti->ti", w, seqs)
        c_mean = sequence_cost(ep, job, frames, mean)
        runs += 1
        diverged += int(not np.isfinite(c_mean))
        if c_mean < best_cost:
            best, best_cost = mean, c_mean
    labels = label_run(ep, job, frames, best) if cfg.sim_labels == "trajectory" else None
    return SimResult(best, recorded, best_cost, runs, runs * T, diverged, labels)


def window(
    rollouts: list[Rollout], states: list[np.ndarray], samples: Samples, s: int, T: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The ``T``-step window that sample ``s`` starts, as recorded: the simulator's state at its
    start, the node positions ``[T + 1, 12, 3]`` (its frames), the world commanded direction
    ``[T + 1, 2]`` (the last step's repeated at a rollout's end) and the actions ``[T, 24]``."""
    r, t = int(samples.rollout[s]), int(samples.step[s])
    ro = rollouts[r]
    gi = [min(t + j, ro.steps - 1) for j in range(T + 1)]
    return states[r][t], ro.node_pos[t : t + T + 1], ro.goal[gi], ro.action[t : t + T]


def jobs_for(
    rollouts: list[Rollout],
    states: list[np.ndarray],
    samples: Samples,
    starts: np.ndarray,
    cfg: CStepConfig,
) -> list[SimJob]:
    """One ``SimJob`` per start point (a sample index that starts a whole ``t_sub`` window)."""
    return [
        SimJob(
            *window(rollouts, states, samples, int(s), cfg.t_sub),
            cfg,
            cfg.seed * 1_000_003 + int(s) + 7 * i,
        )  # fmt: skip
        for i, s in enumerate(starts)
    ]


def subset(imp: Improvement, rows: np.ndarray) -> Improvement:
    """The improvement of the start points ``imp.starts[rows]`` (statistics: the whole one's)."""
    pol = None if imp.policy is None else tuple(a[rows] for a in imp.policy)
    return Improvement(
        imp.starts[rows], imp.u_star[rows], imp.precision[rows], dict(imp.stats),
        None if imp.cost_sampling is None else imp.cost_sampling[rows],
        None if imp.cost_new is None else imp.cost_new[rows],
        pol, None if imp.labels is None else imp.labels.rows(np.asarray(rows)),
    )  # fmt: skip


def improve_in_sim(
    world: Any,
    rollouts: list[Rollout],
    states: list[np.ndarray],
    samples: Samples,
    cfg: CStepConfig,
    max_points: int | None = None,
    workers: int = 1,
    starts: np.ndarray | None = None,
) -> tuple[Improvement, list[SimResult]]:
    """The simulator C-step on every point that starts a whole window (or a random
    ``max_points`` of them, seeded by ``cfg.seed``, or ``starts``), on ``workers`` processes.
    Returns the ``Improvement`` the S-step takes (its ``policy`` the improved open-loop sequences
    as ``K = 0``, ``k = u_t``, ``cov = 0``) and each start's result."""
    from toolchain.pool import run_parallel

    T, du = cfg.t_sub, samples.u.shape[1]
    starts = pick_starts(samples, cfg, max_points, starts)
    if starts.size == 0:
        return Improvement(starts, np.zeros((0, du)), np.zeros((0, du, du)), {"points": 0.0}), []
    t0 = time.perf_counter()
    jobs = jobs_for(rollouts, states, samples, starts, cfg)
    res: list[SimResult] = list(
        run_parallel(world, optimise, [(j,) for j in jobs], workers, STARTS_PER_WORKER)
    )
    wall = time.perf_counter() - t0
    seq = np.stack([r.sequence for r in res])  # [m, T, du]
    u_star = seq[:, 0]
    precision = np.broadcast_to(np.eye(du) / cfg.sim_std_b**2, (len(starts), du, du)).copy()
    rec = np.array([r.cost_recorded for r in res])
    new = np.array([r.cost_improved for r in res])
    ok = np.isfinite(rec) & np.isfinite(new)
    steps = sum(r.steps for r in res)
    stats = {
        "points": float(len(starts)),
        "mean_change_b": float(np.abs(u_star - samples.u[starts]).mean()),
        "predicted_cost_sampling": float(rec[ok].mean()) if ok.any() else float("nan"),
        "predicted_cost_new": float(new[ok].mean()) if ok.any() else float("nan"),
        "improved_points": float(np.mean(new[ok] < rec[ok])) if ok.any() else 0.0,
        "sim_runs": float(sum(r.runs for r in res)),
        "sim_steps": float(steps),
        "simulated_s": steps * CONTROL_DT_S,
        "sim_diverged": float(sum(r.diverged for r in res)),
        "sim_wall_s": wall,
        "sim_kl": cfg.sim_kl,
        "step_kl": cfg.step_kl,
    }
    m, dx = len(starts), samples.x.shape[1]
    policy = (np.zeros((m, T, du, dx)), seq, np.zeros((m, T, du, du)))
    labels = None
    if cfg.sim_labels == "trajectory":
        lab = [r.labels for r in res if r.labels is not None]
        stats["sim_label_runs"] = float(len(lab))  # one replay of the improved sequence each
        labels = Labels(
            np.concatenate([np.full(len(r.labels["goal"]), i) for i, r in enumerate(res)
                            if r.labels is not None]).astype(int),
            *(np.concatenate([x[k] for x in lab]) for k in LABEL_FIELDS),
        )  # fmt: skip
        stats["sim_labels"] = float(len(labels.point))
    return Improvement(starts, u_star, precision, stats, rec, new, policy, labels), res
