"""``python -m toolchain`` (console script ``superball-toolchain``): the offline training CLI.

Subcommands:
  quickstep  search the QuickStep baseline shape (cross-entropy method) and write it as JSON
  steer      choose the frame rule (Delta track offset, hysteresis) that steers a QuickStep shape
  eval       evaluate a controller (bundle, training run, policy or QuickStep JSON) with the
             paper's metrics
  knn        train and export the bottom-triangle classifier from simulated rollouts
  train      GPS-SyNC training from a config file (resumable)
  bundle     package a policy and a classifier as a verified bundle for the onboard service
  results    query the results index, compare two evaluations, check that results still hold
"""

# (this module: the CLI's arguments, one function per subcommand; the handlers: toolchain.cli)

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from onboard import cli
from sim.physics.params import SYSTEM_NAMES
from sim.physics.perturb import parse_pair
from sim.physics.terrain import ROUGH_MEAN_SLOPE_DEG, TERRAINS, parse_rough_field
from toolchain import seeds
from toolchain.backend import KINDS, BackendConfig, from_env

POSITIVE = cli.POSITIVE
WORKERS = cli.integer(1, 1024)
SEED = cli.integer(0, 2**32 - 1)


def _floats(text: str) -> list[float]:
    parse = cli.number(-360.0, 360.0)
    return [parse(x) for x in text.split(",") if x.strip()]


rough_field = cli.reasoned(parse_rough_field)  # --rough-field GRID,CORR,FINE


_perturb_pair = cli.reasoned(parse_pair)  # --perturb NAME=SCALE (sim.physics.perturb)


def _add_run_policy_options(p: argparse.ArgumentParser) -> None:
    """``--iteration``, ``--average`` and ``--ensemble``, which pick the policy of a ``--run``
    (``toolchain.runs.run_policy``)."""
    p.add_argument(
        "--iteration",
        type=cli.integer(0, 1_000_000),
        default=None,
        help="with --run: that iteration's policy-NNN.onnx",
    )
    p.add_argument(
        "--average",
        type=POSITIVE,
        default=None,
        metavar="N",
        help="with --run: the weight average of the last N iterations' policies (ending at "
        "--iteration, default the last one; docs/training.md)",
    )
    p.add_argument(
        "--ensemble",
        type=POSITIVE,
        default=None,
        metavar="N",
        help="with --run: one policy whose output is the mean of the last N iterations' "
        "policies' outputs (ending at --iteration; not with --average; docs/training.md)",
    )


def _add_quickstep(sub: Any, handlers: dict[str, Callable[[argparse.Namespace], int]]) -> None:
    q = sub.add_parser("quickstep", help="search the QuickStep baseline shape")
    q.add_argument("--system", type=str.lower, choices=SYSTEM_NAMES, default="normal")
    q.add_argument("--terrain", choices=TERRAINS, default="flat")
    q.add_argument("--iterations", type=POSITIVE, default=10)
    q.add_argument("--population", type=POSITIVE, default=24)
    q.add_argument("--elite", type=POSITIVE, default=6)
    q.add_argument("--trials", type=POSITIVE, default=6, help="common trials per candidate")
    q.add_argument("--trial-seconds", type=cli.seconds, default=20.0)
    q.add_argument("--no-progress", action="store_true")
    q.add_argument("--seed", type=SEED, default=0)
    q.add_argument(
        "--task",
        choices=["heading", "waypoints"],
        default="heading",
        help="score: progress along a constant heading, or forward speed on waypoints",
    )
    q.add_argument("--workers", type=WORKERS, default=None, help="default: one per core")
    q.add_argument(
        "--init",
        type=quickstep_ref,
        default=None,
        help="continue from an earlier QuickStep JSON (or a search's name)",
    )
    q.add_argument(
        "--init-std",
        type=cli.number(0.0, 1.0),
        default=0.05,
        help="spread around --init, units of b",
    )
    q.add_argument("--out", type=Path, required=True, help="JSON file for the shape")
    q.set_defaults(fn=handlers["quickstep"])


def _add_steer(sub: Any, handlers: dict[str, Callable[[argparse.Namespace], int]]) -> None:
    st = sub.add_parser(
        "steer",
        help="choose the frame rule that steers a QuickStep shape (writes it into the JSON)",
        description="Grid over the Delta track offset (the reduced direction a Delta frame is "
        "chosen for; the shape's own direction of motion) and the hysteresis margin (keep the "
        "last frame on the same face while it is this close to the best), scored by mean "
        "waypoint hits on validation trials (not the evaluation seeds). The best rule goes into "
        "the JSON's 'selection', the whole grid into 'steer'; eval and bundle then use it. "
        "docs/symmetry.md explains the rule.",
    )
    st.add_argument(
        "--quickstep", type=quickstep_ref, required=True, help="QuickStep JSON (or name) to steer"
    )
    st.add_argument(
        "--offsets", type=_floats, default=[-34.0, -26.0, -20.0, 0.0],
        help="Delta track offsets to try, degrees, comma-separated; write --offsets=-34,-26 "
        "(with =) when the list starts with a minus (default -34,-26,-20,0)",
    )  # fmt: skip
    st.add_argument(
        "--hysteresis", type=_floats, default=[0.0, 30.0, 45.0],
        help="hysteresis margins to try, degrees, comma-separated (default 0,30,45)",
    )  # fmt: skip
    st.add_argument("--trials", type=POSITIVE, default=24, help="validation trials per setting")
    st.add_argument("--seconds", type=cli.seconds, default=100.0, help="length of each trial")
    st.add_argument(
        "--seed-base", type=SEED, default=seeds.VALIDATION, help="first validation seed"
    )
    st.add_argument(
        "--system",
        type=str.lower,
        choices=SYSTEM_NAMES,
        default=None,
        help="default: the JSON's system",
    )
    st.add_argument("--workers", type=WORKERS, default=None, help="default: one per core")
    st.add_argument("--out", type=Path, default=None, help="default: rewrite --quickstep")
    st.add_argument("--no-progress", action="store_true")
    st.set_defaults(fn=handlers["steer"])


def run_ref(text: str) -> Path:
    """``--run``: a training run directory, or a run id from the store (``toolchain.store``)."""
    from toolchain.store import cli_path

    return cli.existing_dir(str(cli_path(text, "run")))


def quickstep_ref(text: str) -> Path:
    """``--quickstep``: a QuickStep JSON, or a search's name from the store (``toolchain.store``)."""
    from toolchain.store import cli_path

    return cli.existing_file(str(cli_path(text, "quickstep")))


def evaluation_ref(text: str) -> Path:
    """An evaluation's ``results.json``, or its index id (``eval/NAME``, ``toolchain.store``)."""
    from toolchain.store import evaluation_file

    return cli.existing_file(str(evaluation_file(text)))


def _add_eval(sub: Any, handlers: dict[str, Callable[[argparse.Namespace], int]]) -> None:
    from sim.physics.perturb import Perturbation  # light: dataclasses and sim.physics.errors

    e = sub.add_parser("eval", help="evaluate a controller with the paper's metrics")
    e.add_argument("--bundle", type=cli.bundle_dir, help="bundle directory or registry name")
    e.add_argument(
        "--quickstep", type=quickstep_ref, help="QuickStep JSON from `quickstep`, or its name"
    )
    e.add_argument(
        "--run",
        type=run_ref,
        help="training run directory or run id (its policy.onnx; symmetry-off runs too)",
    )
    _add_run_policy_options(e)
    e.add_argument(
        "--seed-base",
        type=SEED,
        default=None,
        help="trial i resets with seed BASE + i (default 1,000,000: the seeds every result in "
        "reported result uses; pick another base for a validation set)",
    )
    e.add_argument(
        "--policy",
        type=cli.policy_file,
        action="append",
        help="a policy ONNX file (input y [n, 45], output u [n, 24], with symmetry reduction); "
        "repeat it for one policy whose output is the mean of theirs (an output ensemble across "
        "runs, toolchain.export.ensemble_policies)",
    )
    e.add_argument("--name", default=None, help="name in the table")
    e.add_argument("--system", type=str.lower, choices=SYSTEM_NAMES, default="normal")
    e.add_argument(
        "--train-system",
        type=str.lower,
        choices=SYSTEM_NAMES,
        default=None,
        help="for the table's train→test column",
    )
    _add_eval_world_options(e)
    e.add_argument("--trials", type=POSITIVE, default=64)
    e.add_argument("--seconds", type=cli.seconds, default=100.0)
    e.add_argument("--constant-heading", action="store_true", help="hardware-style task (Sec. 8.2)")
    _add_eval_sensing_options(e)
    e.add_argument(
        "--perturb",
        type=_perturb_pair,
        action="append",
        default=[],
        metavar="NAME=SCALE",
        help="a reality-gap perturbation of the simulated robot, repeatable (sim/physics/perturb.py, "
        "docs/robustness.md): SCALE 0 off, 1 its nominal size, 2 twice that; NAME one of "
        + ", ".join(Perturbation.names()),
    )
    e.add_argument("--workers", type=WORKERS, default=None)
    e.add_argument("--no-progress", action="store_true")
    e.add_argument(
        "--out", type=Path, required=True, help="directory for table.md, results.json, tracks.png"
    )
    e.add_argument(
        "--mcap",
        type=cli.output_dir,
        default=None,
        metavar="DIR",
        help="also write the first --mcap-trials trials as DIR/trial-SEED.mcap (the robot a "
        "control step on its terrain, for Foxglove; the telemetry extra; docs/telemetry.md). Keep "
        "DIR out of a committed evaluation: a 100 s trial is a few MB",
    )
    e.add_argument("--mcap-trials", type=POSITIVE, default=1, help="how many for --mcap")
    e.set_defaults(fn=handlers["eval"])


def _add_eval_world_options(e: argparse.ArgumentParser) -> None:
    """``eval``'s options for the world its trials run in: terrain, its seed, slope and field."""
    e.add_argument("--terrain", choices=TERRAINS, default="flat")
    e.add_argument("--terrain-seed", type=SEED, default=0)
    e.add_argument(
        "--slope",
        type=cli.number(0.0, 45.0),
        default=25.0,
        help="ascent, degrees; on the ascent terrain every trial is the paper's Ascent task "
        "(six waypoints up the slope, docs/sim.md) and results.json holds the histogram of "
        "waypoints reached (Fig. 22, also waypoints.png)",
    )
    e.add_argument(
        "--rough-slope",
        type=cli.number(0.0, 80.0, lo_open=True),
        default=ROUGH_MEAN_SLOPE_DEG,
        metavar="DEG",
        help="rough: the mean per-facet slope the mesh's height is scaled to (default 44, the "
        "paper's Rough; lower gives the same hills, gentler: docs/sim.md)",
    )
    e.add_argument(
        "--rough-field",
        type=rough_field,
        default=None,
        metavar="GRID,CORR,FINE",
        help="rough: another field, built as the shipped one on a GRID m grid with a CORR m "
        "correlation length and FINE times the 0.25 m component, scaled to --rough-slope "
        "(default: the shipped 0.25,0.4,0.3; coarser fields have bigger hills at the same "
        "facet slopes: toolchain/research/rough_scale.py, docs/sim.md)",
    )


def _add_eval_sensing_options(e: argparse.ArgumentParser) -> None:
    """``eval``'s options for running a bundle through the service's estimation path."""
    from toolchain import planner

    cli.add_stall_kick(e, "run the controller with")
    planner.add_options(e)
    e.add_argument(
        "--onboard-sensing",
        action="store_true",
        help="with --bundle: run it through the service's estimation path (fusion of the "
        "simulated sensors, kNN face, debouncer; toolchain/onboard_eval.py) instead of the "
        "simulator's true state; the waypoint direction still comes from the task",
    )
    e.add_argument(
        "--debounce",
        type=cli.integer(1, 50),
        default=3,
        help="with --onboard-sensing: the debouncer's count (the service's [control] debounce, "
        "default 3)",
    )
    e.add_argument(
        "--oracle",
        action="append",
        choices=("face", "rest"),
        help="with --onboard-sensing, a diagnosis: replace the classifier's face (face) or the "
        "fused rest lengths (rest) by the truth, to see how much of the onboard gap each causes "
        "(repeatable)",
    )


def _add_knn(sub: Any, handlers: dict[str, Callable[[argparse.Namespace], int]]) -> None:
    k = sub.add_parser("knn", help="train the bottom-triangle kNN classifier and export it to ONNX")
    src = k.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--quickstep",
        type=quickstep_ref,
        help="QuickStep JSON whose rollouts give the training data",
    )
    src.add_argument(
        "--bundle",
        type=cli.bundle_dir,
        help="a bundle (folder or registry name) whose policy's rollouts (true state, exploration "
        "noise) give the training data: the classifier for that policy's own way of rolling",
    )
    k.add_argument("--system", type=str.lower, choices=SYSTEM_NAMES, default="normal")
    k.add_argument("--terrain", choices=TERRAINS, default="flat")
    k.add_argument("--train-rollouts", type=POSITIVE, default=144)
    k.add_argument("--test-rollouts", type=POSITIVE, default=16)
    k.add_argument("--seconds", type=cli.seconds, default=60.0, help="per rollout")
    k.add_argument("-k", type=cli.integer(1, 100), default=5, help="neighbours")
    k.add_argument(
        "--weights",
        choices=["uniform", "distance"],
        default="uniform",
        help="distance weighting is exported through skl2onnx and breaks exact ONNX parity "
        "(float rounding of the weights)",
    )
    k.add_argument(
        "--subsample",
        type=POSITIVE,
        default=4,
        help="keep every n-th training sample (more rollouts, sparser: better accuracy per row)",
    )
    k.add_argument("--workers", type=WORKERS, default=None)
    k.add_argument("--no-progress", action="store_true")
    k.add_argument(
        "--out", type=Path, required=True, help="directory for classifier.onnx and report.json"
    )
    k.set_defaults(fn=handlers["knn"])


def _add_train(sub: Any, handlers: dict[str, Callable[[argparse.Namespace], int]]) -> None:
    t = sub.add_parser(
        "train",
        help="train a GPS-SyNC policy (resumes a killed run in the same --out)",
        description="GPS-SyNC training from a config file (docs/training.md, configs/*.toml). "
        "Writes metrics.jsonl, checkpoint.pt, policy.onnx and curve.png to --out after every "
        "iteration; the same command after a kill resumes from the checkpoint.",
    )
    t.add_argument("--config", type=cli.existing_file, required=True, help="experiment TOML")
    t.add_argument("--out", type=Path, required=True, help="run directory")
    t.add_argument(
        "--stop-after", type=POSITIVE, default=None, help="run at most this many iterations now"
    )
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(fn=handlers["train"])


def _add_bundle(sub: Any, handlers: dict[str, Callable[[argparse.Namespace], int]]) -> None:
    b = sub.add_parser("bundle", help="package policy + classifier as a verified bundle")
    src = b.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--quickstep", type=quickstep_ref, help="QuickStep JSON from `quickstep`, or its name"
    )
    src.add_argument(
        "--run", type=run_ref, help="training run directory or id from `train` (its policy.onnx)"
    )
    src.add_argument(
        "--policy",
        type=cli.policy_file,
        action="append",
        help="a policy ONNX file; repeat it for one policy whose output is the mean of theirs "
        "(an output ensemble across runs); give --train-system and --train-terrain with it",
    )
    _add_run_policy_options(b)
    b.add_argument("--train-system", type=str.lower, choices=SYSTEM_NAMES, default="normal")
    b.add_argument("--train-terrain", choices=["flat", "rough", "ascent"], default="flat")
    b.add_argument(
        "--classifier", type=cli.existing_file, required=True, help="classifier.onnx from `knn`"
    )
    b.add_argument(
        "--evaluation",
        type=evaluation_ref,
        default=None,
        help="results.json from `eval`, or its index id (`toolchain results`)",
    )
    cli.add_stall_kick(b, "write into the manifest, for the service to run:")
    b.add_argument("--out", type=Path, required=True)
    b.set_defaults(fn=handlers["bundle"])


def backend_from_args(a: argparse.Namespace) -> BackendConfig:
    """The backend the options name, the environment's where they are left out."""
    env = from_env()
    return BackendConfig(
        kind=a.backend or env.kind,
        address=env.address if a.ray_address is None else a.ray_address,
        workers=env.workers if a.ray_workers is None else a.ray_workers,
    )


def build_parser(
    handlers: dict[str, Callable[[argparse.Namespace], int]],
) -> argparse.ArgumentParser:
    """The CLI's parser; ``handlers``: subcommand -> the function that runs it."""

    p = cli.ArgumentParser(
        prog="python -m toolchain",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "-v", "--verbose", action="store_true", help="debug logging; tracebacks for errors"
    )
    p.add_argument(
        "--backend",
        choices=KINDS,
        default=None,
        help="where rollouts, trials and the C-step's chunks run: local worker processes "
        "(default) or a Ray cluster (the cluster extra; docs/cluster.md); default: "
        "$SUPERBALL_BACKEND, else local. Results are the same either way",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDRESS",
        help="with --backend ray: the cluster (auto, HOST:6379, ray://HOST:10001); default "
        "$SUPERBALL_RAY_ADDRESS, else a Ray instance started for this command",
    )
    p.add_argument(
        "--ray-workers",
        type=POSITIVE,
        default=None,
        metavar="N",
        help="with --backend ray: simulator actors (default: the cluster's CPUs)",
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    _add_quickstep(sub, handlers)
    _add_steer(sub, handlers)
    _add_eval(sub, handlers)
    _add_knn(sub, handlers)
    _add_train(sub, handlers)
    _add_bundle(sub, handlers)
    from toolchain import results_cmd

    results_cmd.add_parser(sub, handlers)
    return p
