"""The runs behind ``toolchain.research.realise`` (its docstring says what they measure): one
start point's window under each controller from the restored state (``Job``, ``realise``), the
summary over the start points and its table, and the rollouts a check of a run's C-step takes
(``check_rollouts``, shared with ``toolchain.research.observability``)."""

from __future__ import annotations

import argparse
import functools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard import cli
from onboard.constants import REST_MAX_B, REST_MIN_B
from onboard.robot.layout import act, action_to_rest_lengths
from onboard.robot.remap import Remap
from sim.physics.errors import SimulationDiverged
from toolchain.controllers import OnnxPolicy, frame
from toolchain.gps import sim_cstep
from toolchain.gps.cstep import (
    CStepConfig,
    step_cost,
)
from toolchain.gps.reduce import reduced_state
from toolchain.pool import default_workers, run_parallel
from toolchain.rollout import NOISE_AMPLITUDE_B, Rollout

CONTROLLERS = ("replay", "improved", "improved-mean", "policy", "fitted")


def collect_with_states(ep: Any, blob: bytes, seed: int, steps: int) -> tuple[Rollout, np.ndarray]:
    """A training rollout of the policy ONNX ``blob`` (its exploration noise included) and the
    state before each step: the simulator C-step's (``sim_cstep.collect_with_states``)."""
    return sim_cstep.collect_with_states(ep, OnnxPolicy(blob), seed, steps, NOISE_AMPLITUDE_B)


@dataclass(frozen=True, eq=False)
class Job:
    """One start point's sub-trajectory, picklable for a worker."""

    state: np.ndarray  # the simulator's state at the start
    node_pos: np.ndarray  # [T + 1, 12, 3] recorded (for the recorded frames)
    goal: np.ndarray  # [T + 1, 2] recorded world commanded direction
    action: np.ndarray  # [T, 24] recorded (policy + noise)
    K: np.ndarray  # [T, 24, dx]
    k: np.ndarray  # [T, 24]
    cov: np.ndarray  # [T, 24, 24]
    blob: bytes  # the policy ONNX
    subspace: str
    cstep: CStepConfig
    seed: int
    fitted: bytes | None = None  # the network after the S-step (ONNX), or None


def _run(ep: Any, job: Job, kind: str, frames: list[Remap], policy: Any) -> tuple[float, float]:
    """Cost per step of ``kind`` over the sub-trajectory from the restored start, and the CoM's
    mean speed along the commanded direction, m/s (nan: the simulation diverged)."""
    ph, b = ep.physics, ep.cfg.robot.b
    ph.restore(job.state)
    rng = np.random.default_rng(job.seed)
    T = len(job.action)
    costs, forward = [], []
    for t in range(T):
        q, v = ph.nodes()
        h = frames[t]
        if kind == "replay":
            u = job.action[t]
        elif kind in ("policy", "fitted"):
            omega = ph.generalized()[1].reshape(6, 6)[:, :3]
            h = frame(q, job.goal[t])
            u = act(policy, h, ph.rest_m.copy(), omega, job.goal[t], b)[1]
        else:
            x = reduced_state(q, v, h, job.subspace, ph.rest_m.copy(), b, ep.terrain.height)
            u = job.K[t] @ x + job.k[t]
            if kind == "improved":
                w, V = np.linalg.eigh(0.5 * (job.cov[t] + job.cov[t].T))
                u = u + V @ (np.sqrt(np.clip(w, 0.0, None)) * rng.normal(size=len(u)))
        u = np.clip(u, REST_MIN_B, REST_MAX_B)
        try:
            ph.step(action_to_rest_lengths(u, h, b))
        except SimulationDiverged:
            return float("nan"), float("nan")
        q1, v1 = ph.nodes()
        x1 = reduced_state(
            q1, v1, frames[t + 1], job.subspace, ph.rest_m.copy(), b, ep.terrain.height
        )
        g = frames[t].reduce_direction(job.goal[t])
        costs.append(float(step_cost(x1[None], g[None], job.cstep)[0]))
        forward.append(float(v1.mean(axis=0)[:2] @ job.goal[t]))
    return float(np.mean(costs)), float(np.mean(forward))


@functools.lru_cache(maxsize=2)
def _policy(blob: bytes) -> Any:
    """The ONNX policy, one inference session per worker (every job carries the same ones)."""
    from onboard.bundle import onnx_policy

    return onnx_policy(blob)


def realise(ep: Any, job: Job) -> dict[str, float]:
    """Every controller of ``CONTROLLERS`` from one start point."""
    frames = [frame(job.node_pos[t], job.goal[t]) for t in range(len(job.node_pos))]
    policy = _policy(job.blob)
    fitted = _policy(job.fitted) if job.fitted is not None else None
    out = {}
    for kind in CONTROLLERS:
        if kind != "fitted" or fitted is not None:
            pol = fitted if kind == "fitted" else policy
            out[kind], out[f"{kind}/forward"] = _run(ep, job, kind, frames, pol)
    return out


def policy_file(text: str) -> Path:
    """``--policy``: an ONNX file, or ``run:ID@N`` (``toolchain.store.resolve``)."""
    from toolchain.store import StoreError, resolve

    try:
        return cli.existing_file(str(resolve(text)))
    except StoreError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def check_experiment(ap: argparse.ArgumentParser, path: Path) -> Any:
    """A run's experiment TOML for a check of its C-step on fresh rollouts (this module,
    ``toolchain.research.observability``): a usage error unless it parses and its rollouts run on the
    true state with the symmetry reduction, on observation layout 1."""
    from onboard.schema import ConfigError
    from toolchain.gps.run import parse_experiment

    try:
        exp = parse_experiment(path.read_text(), str(path))
    except ConfigError as err:
        ap.error(str(err))
    if exp.gps.rollout_sensing != "true" or not exp.gps.symmetry:
        ap.error("the check runs true-state rollouts with the symmetry reduction only")
    if exp.gps.observation_layout != 1:
        ap.error("the check runs observation layout 1 runs only (docs/layout.md)")
    return exp


@dataclass(frozen=True, eq=False)
class CheckRollouts:
    """What a check of a run's C-step on fresh rollouts (this module,
    ``toolchain.research.observability``) runs: the experiment, the policy ONNX, how many rollouts of
    how many steps, on how many workers, in which world."""

    exp: Any
    blob: bytes
    rollouts: int
    steps: int
    workers: int
    world: Any

    def collect(self, worker: Any, seed: int) -> tuple[list[Any], float]:
        """``worker(ep, blob, seed, steps)`` on each rollout seed ``seed + i`` in parallel: its
        results in seed order, and the seconds they took."""
        t0 = time.perf_counter()
        args = [(self.blob, seed + i, self.steps) for i in range(self.rollouts)]
        got = list(run_parallel(self.world, worker, args, self.workers))
        return got, time.perf_counter() - t0


def check_rollouts(ap: argparse.ArgumentParser, a: argparse.Namespace) -> CheckRollouts:
    """``CheckRollouts`` from the arguments ``--config``, ``--policy``, ``--rollouts``,
    ``--steps`` and ``--workers`` (the config's rollouts and steps, one worker per core, when
    not given); the config is checked by ``check_experiment``."""

    exp = check_experiment(ap, a.config)
    return CheckRollouts(
        exp=exp,
        blob=a.policy.read_bytes(),
        rollouts=a.rollouts or exp.gps.rollouts,
        steps=a.steps or exp.gps.steps,
        workers=a.workers or default_workers(),
        world=exp.world,
    )


def stat(x: np.ndarray) -> dict[str, float]:
    """Mean and standard error of the finite values, and how many were not (diverged)."""
    ok = np.isfinite(x)
    m = int(ok.sum())
    return {
        "mean": float(x[ok].mean()) if m else float("nan"),
        "se": float(x[ok].std() / np.sqrt(m)) if m > 1 else float("nan"),
        "diverged": int((~ok).sum()),
    }


def summarise(
    recorded: np.ndarray,
    predicted_sampling: np.ndarray,
    predicted_new: np.ndarray,
    runs: list[dict[str, float]],
) -> dict[str, Any]:
    """Means (and standard errors) over the start points."""
    realised = {k: np.array([r[k] for r in runs]) for k in CONTROLLERS if k in runs[0]}
    fwd = {k: np.array([r[f"{k}/forward"] for r in runs]) for k in realised}
    rec = np.asarray(recorded)
    base = realised["policy"]
    return {
        # paired over the start points: what each controller gains on the network itself
        "minus_policy": {k: stat(v - base) for k, v in realised.items() if k != "policy"},
        # the CoM's speed along the commanded direction (m/s), and its paired gain
        "forward": {k: stat(v) for k, v in fwd.items()},
        "forward_minus_policy": {
            k: stat(v - fwd["policy"]) for k, v in fwd.items() if k != "policy"
        },
        "recorded": stat(rec),
        "predicted_sampling": stat(np.asarray(predicted_sampling)),
        "predicted_improved": stat(np.asarray(predicted_new)),
        "realised": {kind: stat(v) for kind, v in realised.items()},
        "replay_abs_diff": stat(np.abs(realised["replay"] - rec)),
        "improved_beats_replay": float(np.nanmean(realised["improved"] < realised["replay"])),
        # the share of the predicted gain the improved controller realises in the simulator:
        # (replay - improved) / (predicted sampling - predicted improved), from the means
        "realised_share": _share(
            realised["replay"] - realised["improved"],
            np.asarray(predicted_sampling) - np.asarray(predicted_new),
        ),
    }


def _share(realised_gain: np.ndarray, predicted_gain: np.ndarray) -> float:
    ok = np.isfinite(realised_gain) & np.isfinite(predicted_gain)
    p = float(predicted_gain[ok].mean()) if ok.any() else float("nan")
    return float(realised_gain[ok].mean()) / p if ok.any() and p != 0.0 else float("nan")


def table(out: dict[str, Any]) -> str:
    """One variant as a text table: predicted and realised cost per step, and the paired
    difference to the network's own (negative: better than the network)."""

    def f(s: dict[str, float] | None) -> str:
        if s is None:
            return ""
        more = f" ({s['diverged']} diverged)" if s["diverged"] else ""
        return f"{s['mean']:.3f} ± {s['se']:.3f}{more}"

    r, d, fw, fd = out["realised"], out["minus_policy"], out["forward"], out["forward_minus_policy"]
    rows = [
        ("sampling policy (the recorded actions)", out["predicted_sampling"], out["recorded"], None,
         out.get("recorded_forward"), None),
        ("  the same actions, replayed from the restored state", None, r["replay"], d["replay"],
         fw["replay"], fd["replay"]),
        ("improved local controller, with its noise", out["predicted_improved"], r["improved"],
         d["improved"], fw["improved"], fd["improved"]),
        ("improved local controller, its mean", None, r["improved-mean"], d["improved-mean"],
         fw["improved-mean"], fd["improved-mean"]),
        ("the policy network, no noise", None, r["policy"], None, fw["policy"], None),
    ]  # fmt: skip
    if "fitted" in r:
        rows.append(
            ("the network after the S-step, no noise", None, r["fitted"], d["fitted"],
             fw["fitted"], fd["fitted"])
        )  # fmt: skip
    lines = [
        f"C-step {out.get('method', 'lqg')}, "
        f"{out['subspace']}, KL step {out['step_kl']}, v* {out['v_star_m_s']} m/s, t_sub"
        f" {out['t_sub']}, {out['components']} GMM components per class,"
        f" {out['points']} start points (mean change of the action {out['mean_change_b']:.3f} b)"
        + (
            f"; S-step: {out.get('sim_labels') or 'start'} labels, {out.get('s_step_pairs')} pairs,"
            f" {out.get('epochs')} epochs, blend {out.get('s_step_blend')}"
            if out.get("s_step_pairs")
            else ""
        )
        + ": cost per step, Eq. 15",
        f"{'controller':54s} {'local models predict':>21s} {'simulator':>21s} {'minus network':>21s}"
        f" {'forward (m/s)':>21s} {'minus network':>21s}",
    ]
    lines += [
        f"{a:54s} {f(b):>21s} {f(c):>21s} {f(e):>21s} {f(g):>21s} {f(h):>21s}"
        for a, b, c, e, g, h in rows
    ]
    lines.append(
        f"replay vs recorded: mean |difference| {out['replay_abs_diff']['mean']:.4f}; "
        f"improved below replay on {100 * out['improved_beats_replay']:.0f} % of the points; "
        f"realised share of the predicted gain {100 * out['realised_share']:.0f} %"
    )
    return "\n".join(lines)
