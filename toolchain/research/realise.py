"""Does the simulator realise what the C-step predicts?

Every C-step's local models predict that its improved controllers halve the cost per step, and the
next iteration's rollouts never show it. Either the local models are wrong (the improved
controllers do not do in the simulator what the models say), or the models are right and the
S-step loses the improvement when it fits the network. This tells the two apart:

1. collect rollouts of a policy exactly as a training iteration does (the same smooth exploration
   noise), keeping the simulator's whole state before every control step (``Physics.snapshot``);
2. run the C-step on them (reduction, class GMMs, LQG under the KL step) with the run's settings,
   keeping every start point's whole improved local controller ``u_t = K_t x_t + k_t + N(0, S_t)``;
3. put the simulator back at a random sample of start points (``Physics.restore``) and run the
   sub-trajectory's ``t_sub`` control steps under each of

   * ``replay``: the recorded actions (the policy plus its noise). Its cost is the recorded one up to
     what a restore cannot put back (Bullet's contact manifolds): the check of the method;
   * ``improved``: the improved local controller, with its noise: what ``predicted_cost_new`` is
     a prediction of;
   * ``improved-mean``: the same without noise;
   * ``policy``: the network itself, without noise;
   * ``fitted`` (with ``--s-step``): the network after the S-step a training iteration would
     make from this C-step (all start points, the run's pairs, weighting, duplicates, epochs and
     blend), without noise: whether the network keeps what the improved controllers gain.

Each run's cost per step is Eq. 15 in the recorded trajectory's reduced frames (the C-step's own
measure; the frame at each step is the one the recorded rollout had there, which is the frame the
local model of that step is written in), next to the models' predictions for the sampling and
the improved controllers, and the CoM's speed along the commanded direction (what the waypoint
hits need). ``python -m toolchain.research.realise --help``.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from onboard import cli
from onboard.provenance import provenance
from toolchain import seeds
from toolchain.cli_args import POSITIVE
from toolchain.gps.config import GpsConfig
from toolchain.gps.cstep import (
    fit_class_gmms,
    improve,
    pick_starts,
    step_cost,
    sub_trajectory_starts,
)
from toolchain.gps.reduce import ground_of, reduce_rollouts
from toolchain.gps.sim_cstep import improve_in_sim, subset, window
from toolchain.pool import run_parallel
from toolchain.research.realise_runs import (
    Job,
    check_rollouts,
    collect_with_states,
    policy_file,
    realise,
    stat,
    summarise,
    table,
)
from toolchain.rollout import Rollout


def _add_variant_options(ap: argparse.ArgumentParser) -> None:
    """The settings whose every combination is one variant (a C-step and its S-step)."""
    ap.add_argument(
        "--subspace", nargs="+", default=None, help="the C-step's dynamics state (config's)"
    )
    ap.add_argument("--step-kl", type=float, nargs="+", default=None, help="KL step (config's)")
    ap.add_argument(
        "--v-star", type=float, nargs="+", default=None, help="the cost's v*, m/s (config's)"
    )
    ap.add_argument(
        "--components",
        type=POSITIVE,
        nargs="+",
        default=None,
        help="GMM components per class of the local models' prior (config's)",
    )
    ap.add_argument(
        "--t-sub",
        type=POSITIVE,
        nargs="+",
        default=None,
        help="sub-trajectory length, control steps (config's); another length has other start "
        "points (those that start a whole sub-trajectory) and its costs are over its own length",
    )
    ap.add_argument(
        "--cstep-method",
        nargs="+",
        choices=("lqg", "sim"),
        default=None,
        help="the C-step's model (config's): lqg, the fitted local models; sim, the simulator "
        "from each restored start (toolchain.gps.sim_cstep); its improved controller is the "
        "optimised open-loop action sequence",
    )
    ap.add_argument(
        "--s-step-points",
        type=POSITIVE,
        default=None,
        help="with --s-step: the S-step's C-step on this many start points (default: the "
        "config's max_points; the simulator C-step costs about 1 + iterations (samples + 1) "
        "window runs per point)",
    )
    ap.add_argument(
        "--sim-labels",
        nargs="+",
        choices=("start", "trajectory"),
        default=None,
        help="with --s-step and the simulator C-step: its S-step targets (config's): start, each "
        "start's first improved action; trajectory, every step of the improved sequence at the "
        "state it reaches. One simulator C-step serves both",
    )
    ap.add_argument(
        "--epochs", type=POSITIVE, nargs="+", default=None, help="with --s-step (config's)"
    )
    ap.add_argument(
        "--blend",
        type=float,
        nargs="+",
        default=None,
        help="with --s-step: s_step_blend, the share of the fitted weight change kept (config's)",
    )


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m toolchain.research.realise",
        description=(
            "Run the C-step's improved local controllers in the simulator and compare their "
            "cost with the local models' prediction (docs/training.md). One set of rollouts; "
            "every combination of --subspace, --step-kl, --v-star, --components and --t-sub is "
            "a C-step on it, run from the same start points (for one --t-sub)."
        ),
    )
    ap.add_argument(
        "--config",
        type=cli.existing_file,
        required=True,
        help="the run's experiment TOML (C-step settings)",
    )
    ap.add_argument(
        "--policy",
        type=policy_file,
        required=True,
        help="the policy ONNX whose rollouts are improved: a path or run:ID@N (iteration N of a "
        "committed run, toolchain.store)",
    )
    ap.add_argument("--rollouts", type=POSITIVE, default=None, help="default: the config's")
    ap.add_argument("--steps", type=int, default=None, help="default: the config's")
    ap.add_argument(
        "--points", type=POSITIVE, default=200, help="start points run in the simulator"
    )
    ap.add_argument("--seed", type=int, default=seeds.REALISE, help="first rollout seed")
    _add_variant_options(ap)
    ap.add_argument(
        "--s-step",
        action="store_true",
        help="also run the network after the S-step this C-step gives (all start points)",
    )
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None, help="write results.json here")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    a = ap.parse_args(argv)

    check = check_rollouts(ap, a)
    cfg, blob, world, workers = check.exp.gps, check.blob, check.world, check.workers
    got, rollout_s = check.collect(collect_with_states, a.seed)
    rollouts, states = [r for r, _ in got], [s for _, s in got]
    variants = []
    fit = a.policy if a.s_step else None
    memo: dict[Any, Any] = {}  # one simulator C-step for every S-step variant of it
    labels = a.sim_labels or [cfg.cstep.sim_labels]
    for sub, kl, vs, nc, ts, method, lab, ep, bl in itertools.product(
        a.subspace or [cfg.subspace],
        a.step_kl or [cfg.cstep.step_kl],
        a.v_star or [cfg.cstep.v_star_m_s],
        a.components or [cfg.cstep.components],
        a.t_sub or [cfg.cstep.t_sub],
        a.cstep_method or [cfg.cstep.method],
        labels,
        a.epochs or [cfg.epochs],
        a.blend or [cfg.s_step_blend],
    ):
        if method == "lqg" and lab != labels[0]:
            continue  # the labels are the simulator C-step's
        ccfg = dataclasses.replace(
            cfg.cstep,
            step_kl=kl,
            v_star_m_s=vs,
            components=nc,
            t_sub=ts,
            method=method,
            sim_labels=lab,
        )
        gcfg = dataclasses.replace(cfg, subspace=sub, cstep=ccfg, epochs=ep, s_step_blend=bl)
        if a.s_step_points is not None:
            gcfg = dataclasses.replace(gcfg, max_points=a.s_step_points)
        label_all = "trajectory" in labels
        v = _variant(
            world, rollouts, states, blob, gcfg, a.points, a.seed, workers, fit, memo, label_all
        )
        print(table(v), flush=True)
        variants.append(v)
    cmd = shlex.join(sys.argv[1:] if argv is None else argv)
    out = {
        "command": f"python -m toolchain.research.realise {cmd}",
        "config": str(a.config),
        "policy": str(a.policy),
        "rollouts": check.rollouts,
        "steps": check.steps,
        "seed": a.seed,
        "rollout_s": rollout_s,
        "variants": variants,
        "provenance": provenance(seed_base=a.seed),
    }
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "results.json").write_text(json.dumps(out, indent=1) + "\n")
    return 0


def _variant(
    world: Any,
    rollouts: list[Rollout],
    states: list[np.ndarray],
    blob: bytes,
    cfg: GpsConfig,
    points: int,
    seed: int,
    workers: int,
    s_step_from: Path | None = None,
    memo: dict[Any, Any] | None = None,
    label_all: bool = False,
) -> dict[str, Any]:
    """One C-step on the rollouts, and its improved controllers run from ``points`` starts (the
    same ones for every variant: they depend on ``seed`` and the rollouts only). With
    ``s_step_from`` (the policy ONNX the rollouts ran), also the S-step's network. ``memo``
    keeps each simulator C-step for the variants that differ in their S-step only (with
    ``label_all``, it records the trajectory labels whatever the variant's)."""
    subspace, ccfg = cfg.subspace, cfg.cstep
    t0 = time.perf_counter()
    samples = reduce_rollouts(rollouts, subspace, ground=ground_of(world, subspace))
    T, mp = ccfg.t_sub, cfg.max_points or None
    every = sub_trajectory_starts(samples, T)
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(every, min(points, every.size), replace=False))
    fitted, s_step_s, s_imp, s_pairs, reused_s = None, 0.0, None, 0, 0.0
    if ccfg.method == "sim":
        # one simulator C-step on the S-step's starts and the chosen ones together (each start
        # costs the same whichever set it is in); its time is the C-step's
        s_starts = pick_starts(samples, ccfg, mp) if s_step_from is not None else chosen[:0]
        both = np.union1d(s_starts, chosen)
        run_cfg = dataclasses.replace(ccfg, sim_labels="trajectory") if label_all else ccfg
        whole, reused_s = _sim_c_step(
            world, rollouts, states, samples, run_cfg, both, workers, memo, subspace
        )
        if ccfg.sim_labels == "start":
            whole = dataclasses.replace(whole, labels=None)
        imp = subset(whole, np.searchsorted(both, chosen))
        if s_step_from is not None:
            t_fit = time.perf_counter()
            s_imp = subset(whole, np.searchsorted(both, s_starts))
            fitted, s_pairs = _s_step(rollouts, samples, s_imp, cfg, s_step_from)
            s_step_s = time.perf_counter() - t_fit
    else:
        gmms = fit_class_gmms(samples, ccfg)
        if s_step_from is not None:
            t_fit = time.perf_counter()
            s_imp = improve(samples, gmms, ccfg, max_points=mp, workers=workers)
            fitted, s_pairs = _s_step(rollouts, samples, s_imp, cfg, s_step_from)
            s_step_s = time.perf_counter() - t_fit
        imp = improve(samples, gmms, ccfg, workers=workers, starts=chosen, keep_policy=True)
    assert imp.policy is not None and imp.cost_sampling is not None and imp.cost_new is not None
    t1 = time.perf_counter()
    jobs, recorded, recorded_fwd = _jobs(
        rollouts, states, samples, chosen, imp, blob, cfg, seed, fitted
    )
    # every job restores five times (18 MB each on Rough, sim_cstep.STARTS_PER_WORKER)
    runs = list(run_parallel(world, realise, [(j,) for j in jobs], workers, 40))
    out = summarise(np.array(recorded), imp.cost_sampling, imp.cost_new, runs)
    out["recorded_forward"] = stat(np.array(recorded_fwd))
    out.update(
        {
            **_settings(cfg, samples, imp),
            "points": len(chosen),
            "s_step_pairs": s_pairs,
            # reduction, GMMs and the chosen points' LQG; or the simulator C-step of the chosen
            # and the S-step's points
            "c_step_s": t1 - t0 - s_step_s + reused_s,
            "s_step_points": 0 if s_imp is None else len(s_imp.starts),
            "c_step_stats": {k: v for k, v in imp.stats.items() if k.startswith("sim")},
            "s_step_s": s_step_s,  # with --s-step: its C-step on all points and the fit
            "realise_s": time.perf_counter() - t1,
        }
    )
    return out


def _settings(cfg: GpsConfig, samples: Any, imp: Any) -> dict[str, Any]:
    """A variant's C-step and S-step settings, and its samples' and improvement's size."""
    ccfg = cfg.cstep
    return {
        "subspace": cfg.subspace,
        "method": ccfg.method,
        "t_sub": ccfg.t_sub,
        "step_kl": ccfg.step_kl,
        "v_star_m_s": ccfg.v_star_m_s,
        "components": ccfg.components,
        "sim_labels": ccfg.sim_labels if ccfg.method == "sim" else None,
        "epochs": cfg.epochs,
        "s_step_blend": cfg.s_step_blend,
        "sample_cost": float(step_cost(samples.x_next, samples.goal, ccfg).mean()),
        "mean_change_b": float(np.abs(imp.u_star - samples.u[imp.starts]).mean()),
    }


def _sim_c_step(
    world: Any,
    rollouts: list[Rollout],
    states: list[np.ndarray],
    samples: Any,
    cfg: Any,
    starts: np.ndarray,
    workers: int,
    memo: dict[Any, Any] | None,
    tag: str = "",
) -> tuple[Any, float]:
    """The simulator C-step on ``starts``, from ``memo`` when another variant (of the same
    ``tag``) ran it: then its seconds, which count as this variant's too; else 0."""
    key = (cfg, tag, starts.tobytes())
    memo = {} if memo is None else memo
    if key in memo:
        return memo[key][0], memo[key][1]
    t_c = time.perf_counter()
    got = improve_in_sim(world, rollouts, states, samples, cfg, workers=workers, starts=starts)[0]
    memo[key] = got, time.perf_counter() - t_c
    return got, 0.0


def _jobs(
    rollouts: list[Rollout],
    states: list[np.ndarray],
    samples: Any,
    chosen: np.ndarray,
    imp: Any,
    blob: bytes,
    cfg: GpsConfig,
    seed: int,
    fitted: bytes | None,
) -> tuple[list[Job], list[float], list[float]]:
    """One ``Job`` per chosen start, with the recorded window's cost per step and forward
    speed."""
    K, k, cov = imp.policy
    T, ccfg = cfg.cstep.t_sub, cfg.cstep
    jobs, recorded, recorded_fwd = [], [], []
    for i, s in enumerate(chosen):
        ro, t = rollouts[int(samples.rollout[s])], int(samples.step[s])
        jobs.append(
            Job(
                *window(rollouts, states, samples, int(s), T),
                K[i], k[i], cov[i], blob, cfg.subspace, ccfg, seed + i, fitted,
            )
        )  # fmt: skip
        sub = slice(s, s + T)
        recorded.append(float(step_cost(samples.x_next[sub], samples.goal[sub], ccfg).mean()))
        v = ro.node_vel[t + 1 : t + T + 1].mean(axis=1)[:, :2]
        recorded_fwd.append(float(np.mean(np.sum(v * ro.goal[t : t + T], axis=1))))
    return jobs, recorded, recorded_fwd


def _s_step(
    rollouts: list[Rollout], samples: Any, imp: Any, cfg: GpsConfig, policy: Path
) -> tuple[bytes, int]:
    """The network a training iteration would make from these rollouts and its C-step's
    improvement ``imp`` (its S-step from ``policy``'s weights), as ONNX, and its pairs."""
    from toolchain.gps.pairs import s_step_pairs
    from toolchain.gps.policy_net import export_onnx
    from toolchain.gps.run import load_init
    from toolchain.gps.train import s_step

    y, u, lam, _ = s_step_pairs(rollouts, samples, imp, cfg)
    net, _ = s_step(load_init(policy), y, u, lam, cfg, 0)
    return export_onnx(net), len(y)


if __name__ == "__main__":
    raise SystemExit(main())
