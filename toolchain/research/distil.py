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

The pairs go to ``pairs.npz`` beside them. ``--rounds N``, DAgger (Ross et al. 2011): round k
plans around round k-1's fitted network, on the next seeds, and fits on its own pairs with the
earlier rounds' (and ``--replay DIR ...``'s), warm-started from that network; ``OUT/round-K/``
each, a finished round kept (resume).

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
from typing import Any

import numpy as np

from onboard import cli
from onboard.provenance import provenance
from onboard.robot.layout import ACT_DIM, OBS_DIM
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
    ap.add_argument(
        "--rollouts", type=cli.integer(0, 10_000), default=8,
        help="planner rollouts a round (8); 0: fit the --replay pairs alone",
    )  # fmt: skip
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
    ap.add_argument(
        "--rounds", type=cli.POSITIVE, default=1,
        help="DAgger rounds (1): round k plans around round k-1's network, on the next "
        "--rollouts seeds, and fits with every earlier round's pairs; into OUT/round-K/, "
        "a round already there is kept (resume)",
    )  # fmt: skip
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", type=Path, required=True, help="fitted-*.onnx and results.json")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    a = ap.parse_args(argv)
    exp = check_experiment(ap, a.config)
    if a.rollouts == 0 and (a.rounds > 1 or not a.replay):
        ap.error("--rollouts 0 fits the --replay pairs alone: give --replay, one round")
    if a.rounds > 1 and (len(a.epochs or [0]) > 1 or len(a.blend or [0]) > 1):
        ap.error("--rounds above 1 fits one variant a round: one --epochs and one --blend")
    command = "python -m toolchain.research.distil " + shlex.join(
        sys.argv[1:] if argv is None else argv
    )
    policy, replay = a.policy, list(a.replay)
    for k in range(a.rounds):
        out = a.out if a.rounds == 1 else a.out / f"round-{k + 1}"
        if a.rounds > 1 and (out / "results.json").exists():  # done: resume after it
            done = json.loads((out / "results.json").read_text())
            print(f"{out}: done (its network plans the next round)", flush=True)
        else:
            done = _round(a, exp, policy, a.seed + k * a.rollouts, replay, out, command)
        policy = out / done["variants"][0]["file"]
        replay.append(out)
    return 0


def _planner_pairs(
    a: argparse.Namespace, exp: Any, pcfg: Any, blob: bytes, seed: int
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The planner's (``pcfg``) ``--rollouts`` noise-free rollouts around the policy ONNX
    ``blob`` from ``seed``: its commanded actions as pairs ``(y [n, 45], u [n, 24])`` with their SameTri
    duplicates, and what the rollouts were (labels, residual from the policy, distance, time)."""
    from onboard.bundle import onnx_policy
    from toolchain.controllers import OnnxPolicy
    from toolchain.gps.pairs import duplicates
    from toolchain.gps.train import _collect
    from toolchain.planner import PlannerSpec
    from toolchain.pool import default_workers, run_parallel

    cfg = exp.gps
    t0 = time.perf_counter()
    jobs = [
        (PlannerSpec(pcfg, OnnxPolicy(blob)), seed + i, a.steps, 0.0) for i in range(a.rollouts)
    ]
    rollouts = list(run_parallel(exp.world, _collect, jobs, a.workers or default_workers()))
    rollout_s = time.perf_counter() - t0
    r_idx = np.concatenate([np.full(r.steps, i) for i, r in enumerate(rollouts)])
    t_idx = np.concatenate([np.arange(r.steps) for r in rollouts])
    y = np.concatenate([r.obs for r in rollouts])
    u = np.concatenate([r.action for r in rollouts])
    policy = onnx_policy(blob)  # how far the planner moved from it, at the states it visited
    residual = float(np.mean(np.abs(u - np.array([policy(x) for x in y]))))
    if cfg.same_tri:
        y2, u2, _ = duplicates(rollouts, r_idx, t_idx, u, layout=cfg.observation_layout)
        y, u = np.concatenate([y, y2]), np.concatenate([u, u2])
    com = [np.linalg.norm(r.node_pos[-1].mean(axis=0)[:2] - r.node_pos[0].mean(axis=0)[:2])
           for r in rollouts]  # fmt: skip
    return (
        y,
        u,
        {
            "labels": int(len(t_idx)),
            "mean_residual_b": residual,  # mean |planner's action - the policy's| per cable
            "planner_distance_m": [float(x) for x in com],
            "rollout_s": rollout_s,
        },
    )


def _planner_config(a: argparse.Namespace, cfg: Any) -> Any:
    from toolchain.planner import PlannerConfig

    return PlannerConfig(
        samples=a.planner, horizon=a.planner_horizon, replan=a.planner_replan,
        v_star_m_s=cfg.cstep.v_star_m_s, w_vertical=cfg.cstep.w_vertical,
    )  # fmt: skip


def _round(
    a: argparse.Namespace,
    exp: Any,
    policy_path: Path,
    seed: int,
    replay: list[Path],
    out_dir: Path,
    command: str,
) -> dict[str, Any]:
    """One round: the planner's pairs around ``policy_path`` from ``seed`` (none with
    ``--rollouts 0``), fitted with ``replay``'s, written to ``out_dir``; returns its
    ``results.json``."""
    from toolchain.gps.policy_net import export_onnx
    from toolchain.gps.run import load_init
    from toolchain.gps.train import s_step

    cfg = exp.gps
    pcfg = _planner_config(a, cfg)
    if a.rollouts:
        y, u, info = _planner_pairs(a, exp, pcfg, policy_path.read_bytes(), seed)
    else:  # a fit of the replayed pairs alone
        y, u, info = np.zeros((0, OBS_DIM)), np.zeros((0, ACT_DIM)), {"labels": 0}
    out_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out_dir / "pairs.npz", y=y.astype(np.float32), u=u.astype(np.float32))
    own = len(y)
    for d in replay:
        with np.load(d / "pairs.npz") as z:
            y, u = np.concatenate([y, z["y"]]), np.concatenate([u, z["u"]])
    variants = []
    t1 = time.perf_counter()
    for ep, bl in itertools.product(a.epochs or [cfg.epochs], a.blend or [cfg.s_step_blend]):
        gcfg = dataclasses.replace(cfg, epochs=ep, s_step_blend=bl)
        net, losses = s_step(load_init(policy_path), y, u, None, gcfg, 0)
        name = f"fitted-e{ep}-b{bl:g}.onnx"
        (out_dir / name).write_bytes(export_onnx(net))
        variants.append({"file": name, "epochs": ep, "blend": bl, "loss": losses[-1]})
        print(f"{out_dir / name}: {len(y)} pairs, final loss {losses[-1]:.5f}", flush=True)
    doc = {
        "command": command,
        "config": str(a.config),
        "policy": str(policy_path),
        "planner": pcfg.as_dict(),
        "rollouts": a.rollouts,
        "steps": a.steps,
        "seed": seed,
        "pairs": own,  # this round's (pairs.npz)
        "replay": [str(d) for d in replay],
        "fit_pairs": int(len(y)),  # with the replayed rounds'
        "fit_s": time.perf_counter() - t1,
        **info,
        "variants": variants,
        "provenance": provenance(seed_base=seed),
    }
    (out_dir / "results.json").write_text(json.dumps(doc, indent=1) + "\n")
    return doc


if __name__ == "__main__":
    raise SystemExit(main())
