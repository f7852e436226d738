"""Does the network keep what the planner does? (beyond the paper)

The traversability oracle (``toolchain eval --planner``, ``toolchain/planner.py``) plans on the
simulator around a policy, closed-loop. If it rolls far better than the policy, the physics
allows it and the gap is a learning gap. This check takes the planner as the C-step's teacher:

1. run ``--rollouts`` noise-free rollouts of the planner around the policy (``--planner``
   samples a replan, ``--planner-replan``), on the distil seeds (``toolchain.seeds.DISTIL``),
   recording at every step the policy's observation and the action the planner commanded,
   written in the policy's frame (``Decision.reduced_action``);
2. fit the policy to those pairs, with their SameTri duplicates, as the run's S-step does
   (warm-started; each ``--epochs`` and ``--blend`` a variant);
3. write each fitted network as ONNX, to evaluate without the planner
   (``toolchain eval --policy``) on validation seeds.

The pairs go to ``pairs.npz`` beside them. DAgger rounds (Ross et al. 2011): plan around the last
round's fitted network, on seeds no round used, and fit on this round's pairs with the earlier
rounds' (``--replay DIR ...``, their ``pairs.npz``), warm-started from that network.

``python -m toolchain.research.distil --help``.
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

import numpy as np

from onboard import cli
from onboard.provenance import provenance
from toolchain import seeds
from toolchain.research.realise_runs import check_experiment, policy_file


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m toolchain.research.distil",
        description="Fit a policy to the planner's actions on the planner's own rollouts "
        "around it, and write the fitted networks (docs/training.md, 'The planner').",
    )
    ap.add_argument("--config", type=cli.existing_file, required=True, help="the run's TOML")
    ap.add_argument("--policy", type=policy_file, required=True, help="ONNX or run:ID@N")
    ap.add_argument("--rollouts", type=cli.POSITIVE, default=8)
    ap.add_argument("--steps", type=cli.POSITIVE, default=250, help="control steps each")
    ap.add_argument("--planner", type=cli.POSITIVE, default=8, help="samples a replan")
    ap.add_argument("--planner-replan", type=cli.POSITIVE, default=2)
    ap.add_argument("--planner-horizon", type=cli.POSITIVE, default=10)
    ap.add_argument("--epochs", type=cli.POSITIVE, nargs="+", default=None, help="(config's)")
    ap.add_argument("--blend", type=float, nargs="+", default=None, help="(config's)")
    ap.add_argument("--seed", type=int, default=seeds.DISTIL, help="first rollout seed")
    ap.add_argument(
        "--replay", type=Path, nargs="*", default=[],
        help="earlier rounds' output folders: their pairs.npz join this round's fit",
    )  # fmt: skip
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", type=Path, required=True, help="fitted-*.onnx and results.json")
    return ap


def main(argv: list[str] | None = None) -> int:
    from toolchain.controllers import OnnxPolicy
    from toolchain.gps.pairs import duplicates
    from toolchain.gps.policy_net import export_onnx
    from toolchain.gps.run import load_init
    from toolchain.gps.train import _collect, s_step
    from toolchain.planner import PlannerConfig, PlannerSpec
    from toolchain.pool import default_workers, run_parallel

    ap = _parser()
    a = ap.parse_args(argv)
    exp = check_experiment(ap, a.config)
    cfg = exp.gps
    pcfg = PlannerConfig(
        samples=a.planner, horizon=a.planner_horizon, replan=a.planner_replan,
        v_star_m_s=cfg.cstep.v_star_m_s, w_vertical=cfg.cstep.w_vertical,
    )  # fmt: skip
    spec = PlannerSpec(pcfg, OnnxPolicy(a.policy.read_bytes()))
    t0 = time.perf_counter()
    jobs = [(spec, a.seed + i, a.steps, 0.0) for i in range(a.rollouts)]
    rollouts = list(run_parallel(exp.world, _collect, jobs, a.workers or default_workers()))
    rollout_s = time.perf_counter() - t0
    r_idx = np.concatenate([np.full(r.steps, i) for i, r in enumerate(rollouts)])
    t_idx = np.concatenate([np.arange(r.steps) for r in rollouts])
    y = np.concatenate([r.obs for r in rollouts])
    u = np.concatenate([r.action for r in rollouts])
    # how far the planner moved from the policy, at the states it visited
    from onboard.bundle import onnx_policy

    policy = onnx_policy(a.policy.read_bytes())
    residual = float(np.mean(np.abs(u - np.array([policy(x) for x in y]))))
    if cfg.same_tri:
        y2, u2, _ = duplicates(rollouts, r_idx, t_idx, u, layout=cfg.observation_layout)
        y, u = np.concatenate([y, y2]), np.concatenate([u, u2])
    a.out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(a.out / "pairs.npz", y=y.astype(np.float32), u=u.astype(np.float32))
    own = len(y)
    for d in a.replay:
        with np.load(d / "pairs.npz") as z:
            y, u = np.concatenate([y, z["y"]]), np.concatenate([u, z["u"]])
    variants = []
    t1 = time.perf_counter()
    for ep, bl in itertools.product(a.epochs or [cfg.epochs], a.blend or [cfg.s_step_blend]):
        gcfg = dataclasses.replace(cfg, epochs=ep, s_step_blend=bl)
        net, losses = s_step(load_init(a.policy), y, u, None, gcfg, 0)
        name = f"fitted-e{ep}-b{bl:g}.onnx"
        (a.out / name).write_bytes(export_onnx(net))
        variants.append({"file": name, "epochs": ep, "blend": bl, "loss": losses[-1]})
        print(f"{name}: {len(y)} pairs, final loss {losses[-1]:.5f}", flush=True)
    fit_s = time.perf_counter() - t1
    com = [np.linalg.norm(r.node_pos[-1].mean(axis=0)[:2] - r.node_pos[0].mean(axis=0)[:2])
           for r in rollouts]  # fmt: skip
    out = {
        "command": "python -m toolchain.research.distil "
        + shlex.join(sys.argv[1:] if argv is None else argv),
        "config": str(a.config),
        "policy": str(a.policy),
        "planner": pcfg.as_dict(),
        "rollouts": a.rollouts,
        "steps": a.steps,
        "seed": a.seed,
        "pairs": own,  # this round's (pairs.npz)
        "replay": [str(d) for d in a.replay],
        "fit_pairs": int(len(y)),  # with the replayed rounds'
        "fit_s": fit_s,
        "labels": int(len(t_idx)),
        "mean_residual_b": residual,  # mean |planner's action - the policy's| per cable
        "planner_distance_m": [float(x) for x in com],
        "rollout_s": rollout_s,
        "variants": variants,
        "provenance": provenance(seed_base=a.seed),
    }
    (a.out / "results.json").write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
