"""How much of the C-step's improvement the policy's observation can see.

On Rough, ``toolchain.research.realise`` finds that the network after the S-step keeps a small part of
what the improved local controllers gain (results/ablation/README.md). The S-step regresses the
improved action u* on the observation y (paper Sec. 3.2, 6.3: bottom triangle type, reduced
rest lengths, bar angular velocities, waypoint direction), which holds no position and no
tilt. On Flat the bottom triangle's pose relative to the CoM nearly follows from the shape, so
y nearly carries it; on Rough the same shape sits on ground tilted any way, and u* (a function
of the C-step's state x-breve: the CoM velocity and the bottom nodes' CoM-relative positions,
gravity-up) may depend on what y cannot see.

This measures it. It collects one training iteration's rollouts of a policy (the run's config:
world, exploration noise, rollouts x steps), runs that config's C-step on every start point, and
fits the same regressor to the change the C-step asks for, d = u* - pi(y) (pi: the policy
network without noise), from four inputs: y; y plus the support's tilt (the bottom triangle's
upward normal, forward and left: 2 numbers, what accelerometers can measure); y plus the bottom
nodes' CoM-relative positions (9 numbers: the tilt, the triangle's shape and where the CoM sits
over it); y plus the whole x-breve (also the CoM velocity). Each fit trains on 80 % of the
rollouts and is scored on the other 20 %: the share of d's variance it explains there (R^2, over
all 24 outputs). A gap between the first row and the others that is larger on Rough than on
Flat is what the observation cannot see there. u* is built from x-breve, so the x-breve rows
have an advantage on both terrains; the comparison is the gap's size on one against the other.

    python -m toolchain.research.observability --config configs/ablation/rough44-long.toml \\
        --policy results/train/rough44-long/policy-002.onnx --rollouts 100 --steps 250
    # 8-13 minutes on the 2-core dev machine (rollouts, C-step, four MLP fits)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from onboard import cli
from onboard.provenance import provenance
from toolchain import seeds
from toolchain.cli_args import POSITIVE

FEATURES = ("y", "y + support tilt", "y + bottom nodes", "y + x-breve")


def collect_one(ep: Any, blob: bytes, seed: int, steps: int) -> Any:
    """A training rollout of the policy ONNX ``blob`` (the training's exploration noise)."""
    from onboard.bundle import onnx_policy
    from toolchain.controllers import ReducedController
    from toolchain.rollout import collect

    return collect(ep, ReducedController(onnx_policy(blob), ep.cfg.robot.b), seed, steps)


def support_tilt(bottom: np.ndarray) -> np.ndarray:
    """The bottom triangle's upward unit normal, its x and y components (forward and left in
    the reduced frame, which is gravity-up), from its nodes' CoM-relative positions ``[n, 9]``:
    how the support is tilted, what the robot's accelerometers can tell it."""
    from onboard.robot.layout import upward_normals

    return upward_normals(bottom.reshape(-1, 3, 3))[:, :2]


def explained(x: np.ndarray, d: np.ndarray, train: np.ndarray, seed: int) -> tuple[float, float]:
    """Held-out and training R^2 of an MLP (2 x 128, early stopping) from ``x`` to ``d``."""
    from sklearn.neural_network import MLPRegressor
    from sklearn.preprocessing import StandardScaler

    sx = StandardScaler().fit(x[train])
    mean = d[train].mean(axis=0)
    scale = d[train].std() or 1.0
    net = MLPRegressor(
        hidden_layer_sizes=(128, 128),
        early_stopping=True,
        max_iter=300,
        random_state=seed,
    )
    net.fit(sx.transform(x[train]), (d[train] - mean) / scale)

    def r2(rows: np.ndarray) -> float:
        pred = net.predict(sx.transform(x[rows])) * scale + mean
        return float(1.0 - np.sum((d[rows] - pred) ** 2) / np.sum((d[rows] - mean) ** 2))

    return r2(~train), r2(train)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m toolchain.research.observability",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    ap.add_argument("--config", type=cli.existing_file, required=True, help="the run's TOML")
    ap.add_argument("--policy", type=cli.existing_file, required=True, help="the policy ONNX")
    ap.add_argument("--rollouts", type=POSITIVE, default=None, help="default: the config's")
    ap.add_argument("--steps", type=POSITIVE, default=None, help="default: the config's")
    ap.add_argument("--seed", type=int, default=seeds.OBSERVABILITY, help="first rollout seed")
    ap.add_argument("--workers", type=POSITIVE, default=None)
    ap.add_argument("--out", type=Path, default=None, help="write results.json here")
    a = ap.parse_args(argv)

    from onboard.bundle import run_onnx
    from toolchain.gps.cstep import fit_class_gmms, improve
    from toolchain.gps.reduce import ground_of, reduce_rollouts
    from toolchain.research.realise_runs import check_rollouts

    check = check_rollouts(ap, a)
    t0 = time.perf_counter()
    exp, cfg, blob, n, workers = check.exp, check.exp.gps, check.blob, check.rollouts, check.workers
    rollouts, rollout_s = check.collect(collect_one, a.seed)
    samples = reduce_rollouts(rollouts, cfg.subspace, ground=ground_of(check.world, cfg.subspace))
    imp = improve(
        samples,
        fit_class_gmms(samples, cfg.cstep),
        cfg.cstep,
        max_points=cfg.max_points or None,
        workers=workers,
    )
    idx = imp.starts
    y = samples.obs[idx]
    pi = run_onnx(blob, y).astype(float)
    d = imp.u_star - pi
    xb = samples.x[idx]
    if xb.shape[1] < 12:
        ap.error("the config's subspace must start with bottom3, lower6 or all12")
    inputs = {
        "y": y,
        "y + support tilt": np.hstack([y, support_tilt(xb[:, 3:12])]),
        "y + bottom nodes": np.hstack([y, xb[:, 3:12]]),
        "y + x-breve": np.hstack([y, xb]),
    }
    rng = np.random.default_rng(a.seed)
    held = rng.choice(n, max(1, n // 5), replace=False)
    train = ~np.isin(samples.rollout[idx], held)
    rows = {}
    for name in FEATURES:
        test_r2, train_r2 = explained(inputs[name], d, train, a.seed)
        rows[name] = {"held_out_r2": test_r2, "train_r2": train_r2}
        print(f"{name:18s} held-out R^2 {test_r2:6.3f}   training R^2 {train_r2:6.3f}", flush=True)
    out = {
        "command": "python -m toolchain.research.observability "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "config": str(a.config),
        "policy": str(a.policy),
        "terrain": exp.world.terrain,
        "rollouts": n,
        "steps": check.steps,
        "seed": a.seed,
        "points": int(idx.size),
        "held_out_points": int((~train).sum()),
        "change_rms_b": float(np.sqrt(np.mean(d**2))),
        "rollout_s": rollout_s,
        "wall_s": time.perf_counter() - t0,
        "fits": rows,
        "provenance": provenance(seed_base=a.seed),
    }
    print(f"|u* - pi(y)| rms {out['change_rms_b']:.4f} b over {idx.size} points", flush=True)
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "results.json").write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
