"""``python -m toolchain`` (console script ``superball-toolchain``): the offline training CLI.

Subcommands:
  quickstep  search the QuickStep baseline shape (cross-entropy method) and write it as JSON
  steer      choose the frame rule (Delta track offset, hysteresis) that steers a QuickStep shape
  eval       evaluate a controller (bundle or QuickStep JSON) with the paper's metrics
  knn        train and export the bottom-triangle classifier from simulated rollouts
  bundle     package a policy and a classifier as a verified bundle for the onboard service
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from onboard import cli
from onboard.constants import BAR_LENGTH_M

log = logging.getLogger("toolchain")
TERRAINS = ("flat", "rough", "ascent")
SYSTEM_NAMES = ("hardware", "normal", "fast", "lowgrav", "lgfast")  # sim.params.SYSTEMS
POSITIVE = cli.integer(1, 1_000_000)
WORKERS = cli.integer(1, 1024)
SEED = cli.integer(0, 2**32 - 1)


def _cmd_quickstep(a: argparse.Namespace) -> int:
    from toolchain.pool import WorldSpec
    from toolchain.quickstep import CemConfig, search

    cfg = CemConfig(
        iterations=a.iterations,
        population=a.population,
        elite=a.elite,
        trials=a.trials,
        trial_s=a.trial_seconds,
        seed=a.seed,
        task=a.task,
    )
    spec = WorldSpec(system=a.system, terrain=a.terrain)
    t0 = time.perf_counter()
    init, earlier = None, []
    if a.init:
        prev = json.loads(a.init.read_text())
        init, earlier = np.asarray(prev["u_bar_b"]), prev.get("history", [])
    from tqdm import tqdm

    total = cfg.iterations * cfg.population * cfg.trials
    with tqdm(total=total, desc="quickstep", unit="trial", disable=a.no_progress) as bar:
        u, history = search(
            spec, cfg, workers=a.workers, init=init, init_std_b=a.init_std if a.init else None,
            log=lambda msg, **_: bar.write(msg), on_trial=lambda: bar.update(1),
        )  # fmt: skip
    history = earlier + history
    out = {
        "kind": "quickstep",
        "u_bar_b": [round(float(x), 6) for x in u],
        "system": a.system,
        "terrain": a.terrain,
        "search": cfg.__dict__,
        "history": history,
        "wall_s": round(time.perf_counter() - t0, 1),
        "command": "python -m toolchain " + " ".join(sys.argv[1:]),
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1) + "\n")
    print(
        f"quickstep: wrote {a.out} (best {100 * max(h['best_m_s'] for h in history):.1f} cm/s on the search trials)"
    )
    return 0


def _cmd_steer(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    from toolchain.pool import WorldSpec
    from toolchain.steer import grid_search

    if not a.quickstep.is_file():
        raise cli.UsageError(f"no QuickStep JSON {a.quickstep}")
    q = json.loads(a.quickstep.read_text())
    t0 = time.perf_counter()

    def progress(it: object, total: int) -> object:
        return tqdm(it, total=total, desc="steer", unit="trial", disable=a.no_progress)

    try:
        rule, points = grid_search(
            WorldSpec(system=a.system or q["system"], terrain=q.get("terrain", "flat")),
            np.asarray(q["u_bar_b"]),
            a.offsets,
            a.hysteresis,
            a.trials,
            a.seconds,
            seed_base=a.seed_base,
            workers=a.workers,
            progress=progress,  # type: ignore[arg-type]
        )
    except ValueError as err:
        raise cli.UsageError(f"steer: {err}") from err
    wall = time.perf_counter() - t0
    print("| Delta track (deg) | hysteresis (deg) | hits | misses | forward (cm/s) |")
    print("|---|---|---|---|---|")
    for p in points:
        print(
            f"| {p.delta_track_deg:g} | {p.hysteresis_deg:g} | {p.hits:.2f} | {p.misses:.2f} | "
            f"{p.forward_cm_s:.1f} |"
        )
    q["selection"] = rule.as_dict()
    q["steer"] = {
        "trials": a.trials,
        "seconds": a.seconds,
        "seed_base": a.seed_base,
        "grid": [p.as_dict() for p in points],
        "wall_s": round(wall, 1),
        "command": "python -m toolchain " + " ".join(sys.argv[1:]),
    }
    out = a.out or a.quickstep
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(q, indent=1) + "\n")
    d = rule.as_dict()
    print(
        f"steer: Delta track {d['delta_track_deg']:g} deg, hysteresis {d['hysteresis_deg']:g} deg "
        f"-> {out} ({wall:.0f} s wall)"
    )
    return 0


def _floats(text: str) -> list[float]:
    parse = cli.number(-360.0, 360.0)
    return [parse(x) for x in text.split(",") if x.strip()]


def _controller_spec(a: argparse.Namespace) -> tuple[str, object]:
    if getattr(a, "oracle", None) and not getattr(a, "onboard_sensing", False):
        raise cli.UsageError("--oracle needs --onboard-sensing")
    if getattr(a, "onboard_sensing", False):
        if not a.bundle:
            raise cli.UsageError("--onboard-sensing needs --bundle (the service runs bundles)")
        return ("onboard-bundle", (str(a.bundle), a.debounce, tuple(a.oracle or ())))
    if a.bundle:
        return ("bundle", str(a.bundle))
    if a.quickstep:
        return ("quickstep-json", str(a.quickstep))
    if getattr(a, "policy", None):
        if not a.policy.is_file():
            raise cli.UsageError(f"no policy file {a.policy}")
        return ("onnx", a.policy.read_bytes())
    if a.run:
        policy, cfg = _run_policy(a.run, a.iteration, a.average)
        return ("onnx" if cfg.get("symmetry", True) else "onnx-nosym", policy)
    raise cli.UsageError("give --bundle DIR, --quickstep JSON, --run DIR or --policy ONNX")


def _run_policy(
    run: Path, iteration: int | None = None, average: int | None = None
) -> tuple[bytes, dict[str, object]]:
    """A training run's latest policy ONNX (or iteration ``iteration``'s, ``policy-NNN.onnx``)
    and its config (``docs/training.md``). ``average``: the weight average of that many
    iterations' policies, ending at ``iteration`` (default: the last one)."""
    import tomllib

    if not (run / "config.toml").is_file():
        raise cli.UsageError(f"{run} is not a training run directory (no config.toml)")
    cfg = tomllib.loads((run / "config.toml").read_text())
    if average is None:
        name = "policy.onnx" if iteration is None else f"policy-{iteration:03d}.onnx"
        if not (run / name).is_file():
            raise cli.UsageError(f"{run} has no {name}")
        return (run / name).read_bytes(), cfg
    from toolchain.export import average_policies

    done = sorted(int(p.stem.split("-")[1]) for p in run.glob("policy-[0-9][0-9][0-9].onnx"))
    last = done[-1] if done and iteration is None else iteration
    if last is None or average < 1:
        raise cli.UsageError(f"{run}: nothing to average (iterations found: {len(done)})")
    wanted = list(range(last - average + 1, last + 1))
    missing = [i for i in wanted if i not in done]
    if missing:
        raise cli.UsageError(
            f"{run}: --average {average} ending at iteration {last} needs policy-NNN.onnx for "
            f"iterations {wanted[0]}..{last}; missing {missing[:5]}"
        )
    try:
        blob = average_policies([(run / f"policy-{i:03d}.onnx").read_bytes() for i in wanted])
    except ValueError as err:
        raise cli.UsageError(f"{run}: cannot average its policies: {err}") from err
    return blob, cfg


def _eval_trial(
    ep: Any, spec: tuple[str, object], seed: int, seconds: float, constant: bool, heading: float
) -> tuple[object, list[list[float]]]:
    from toolchain.evaluate import run_trial
    from toolchain.onboard_eval import controller_for

    ctrl = controller_for(spec, ep)
    r = run_trial(ep, ctrl, seed, seconds, constant_heading=constant, heading_rad=heading)
    shown = max(len(r.waypoints_hit) + len(r.waypoints_missed) + 2, 2)
    return r, ep.tracker.points[:shown].tolist()


def _perturb_pair(text: str) -> tuple[str, float]:
    """``--perturb NAME=SCALE`` (``sim.perturb``)."""
    from sim.perturb import parse_pair

    try:
        return parse_pair(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _cmd_eval(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sim.perturb import Perturbation
    from toolchain.evaluate import TABLE_HEADER, eval_seeds, plot_tracks, summarise, table_row
    from toolchain.pool import WorldSpec, run_parallel

    spec = _controller_spec(a)
    try:
        perturb = Perturbation.from_pairs(a.perturb)
    except ValueError as err:
        raise cli.UsageError(f"--perturb: {err}") from err
    world = WorldSpec(
        system=a.system,
        terrain=a.terrain,
        terrain_seed=a.terrain_seed,
        slope_deg=a.slope,
        perturb=perturb.pairs(),
    )
    seeds = eval_seeds(a.trials, a.seed_base)
    rng = np.random.default_rng(0)
    headings = rng.uniform(-np.pi, np.pi, a.trials)
    t0 = time.perf_counter()
    results, paths = [], []
    args = [
        (spec, s, a.seconds, a.constant_heading, float(h))
        for s, h in zip(seeds, headings, strict=True)
    ]
    interrupted = False
    with tqdm(
        total=len(args), desc=f"eval {a.system}/{a.terrain}", unit="trial", disable=a.no_progress
    ) as bar:
        try:
            for r, wp in run_parallel(world, _eval_trial, args, a.workers):
                results.append(r)
                paths.append(np.array(wp))
                bar.update(1)
        except KeyboardInterrupt:  # Ctrl-C: keep and write the trials that finished
            interrupted = True
    if not results:
        print("eval: interrupted before any trial finished; nothing written", file=sys.stderr)
        return 130
    wall = time.perf_counter() - t0
    seeds = seeds[: len(results)]
    s = summarise(results)
    source = a.bundle or a.run or a.policy or a.quickstep
    name = a.name or (Path(source).name if a.bundle or a.run else Path(source).stem)
    row = table_row(name, f"{a.train_system or '?'}→{a.system}", s)
    a.out.mkdir(parents=True, exist_ok=True)
    task = "constant heading" if a.constant_heading else "waypoints"
    if a.onboard_sensing:
        task += ", onboard sensing"
        if a.oracle:
            task += f" (true {' and '.join(a.oracle)})"
    if perturb.active:
        task += f", perturbed ({perturb.describe()})"
    if interrupted:
        task += f", interrupted after {len(results)} of {a.trials} trials"
    (a.out / "table.md").write_text(
        f"{len(results)} trials × {a.seconds:g} s, {a.terrain}, {task}, seeds {seeds[0]}..{seeds[-1]}\n\n"
        f"{TABLE_HEADER}\n{row}\n\nwall time {wall:.0f} s; command: python -m toolchain {' '.join(sys.argv[1:])}\n"
    )
    (a.out / "results.json").write_text(
        json.dumps(
            {
                "controller": name,
                "system": a.system,
                "terrain": a.terrain,
                "task": task,
                "perturb": dict(perturb.pairs()),
                "trials": len(results),
                "trials_asked": a.trials,
                "seconds": a.seconds,
                "seeds": seeds,
                "wall_s": round(wall, 1),
                "summary": s,
                "per_trial": [r.as_dict() for r in results],
                "command": "python -m toolchain " + " ".join(sys.argv[1:]),
            },
            indent=1,
        )
        + "\n"
    )
    plot_tracks(results, paths, a.out / "tracks.png", f"{name} on {a.system}/{a.terrain} ({task})")
    print(TABLE_HEADER)
    print(row)
    if a.constant_heading:
        print(
            f"constant heading: distance {s['distance_m']['mean']:.2f} ± {s['distance_m']['std']:.2f} m, "
            f"speed {100 * s['distance_m']['mean'] / a.seconds:.1f} cm/s, drift {s['drift_deg']['mean']:.1f} ± {s['drift_deg']['std']:.1f} deg"
        )
    print(f"eval: trials={len(results)} wall_s={wall:.0f} out={a.out}")
    if interrupted:
        print(
            f"eval: interrupted; the {len(results)} finished trials are in {a.out}", file=sys.stderr
        )
        return 130
    return 0


def _cmd_knn(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    from onboard.bundle import run_onnx_each
    from onboard.bundle_writer import knn_graph
    from toolchain import knn
    from toolchain.export import knn_onnx
    from toolchain.pool import WorldSpec

    controller: tuple[str, object] | None = None
    if a.bundle:  # the classifier for this bundle, trained on its own policy's rollouts
        u, selection, controller = None, None, ("bundle", str(a.bundle))
    else:
        q = json.loads(a.quickstep.read_text())
        u, selection = np.asarray(q["u_bar_b"]), q.get("selection")  # the JSON's frame rule
    world = WorldSpec(system=a.system, terrain=a.terrain)
    steps = round(a.seconds / 0.1)
    train_seeds = [2_000_000 + i for i in range(a.train_rollouts)]
    test_seeds = [3_000_000 + i for i in range(a.test_rollouts)]
    t0 = time.perf_counter()
    with tqdm(
        total=a.train_rollouts + a.test_rollouts,
        desc="kNN rollouts",
        unit="rollout",
        disable=a.no_progress,
    ) as bar:
        x, y = knn.collect_samples(
            world, u, train_seeds, steps, a.workers, bar, selection, controller
        )
        xt, yt = knn.collect_samples(
            world, u, test_seeds, steps, a.workers, bar, selection, controller
        )
    # consecutive control steps are strongly correlated: for a given number of rows (= bundle
    # size and onboard time), more rollouts sampled sparser win (flat/normal, 14,424 rows:
    # 48 rollouts every 2nd step 91.3 %, 144 rollouts every 6th 92.7 %)
    x, y = x[:: a.subsample], y[:: a.subsample]
    model = knn.train(x, y, a.k, a.weights)
    rep = knn.report(model, xt, yt)
    # the graph from the rows and labels the model was fitted on (weighted votes: skl2onnx)
    blob = knn_graph(x, y, a.k) if a.weights == "uniform" else knn_onnx(model, "skl2onnx")
    onnx_pred = run_onnx_each(blob, xt).reshape(-1)  # one at a time, as on the robot
    skl_pred = model.predict(xt)
    rep["onnx_equals_sklearn"] = int(np.sum(onnx_pred == skl_pred))
    rep["train_samples"] = int(len(y))
    rep["k"] = a.k
    rep["weights"] = a.weights
    rep["subsample"] = a.subsample
    rep["wall_s"] = round(time.perf_counter() - t0, 1)
    rep["command"] = "python -m toolchain " + " ".join(sys.argv[1:])
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "classifier.onnx").write_bytes(blob)
    (a.out / "report.json").write_text(json.dumps(rep, indent=1) + "\n")
    print(
        f"knn: held-out accuracy {100 * rep['accuracy']:.2f} % on {rep['samples']} samples "
        f"({rep['errors_between_neighbouring_faces']} of {rep['errors']} errors between neighbouring faces); "
        f"ONNX equals scikit-learn on {rep['onnx_equals_sklearn']} of {rep['samples']}"
    )
    return 0 if rep["onnx_equals_sklearn"] == rep["samples"] else 1


def _cmd_train(a: argparse.Namespace) -> int:
    from toolchain.gps.run import train_run

    t0 = time.perf_counter()
    metrics = train_run(
        a.config.read_text(),
        a.out,
        progress=not a.no_progress,
        stop_after=a.stop_after,
        source=str(a.config),
    )
    for m in metrics:
        print(
            f"iteration {int(m['iteration'])}: sample cost {m['sample_cost']:.4f}, speed to goal "
            f"{m['speed_to_goal_cm_s']:.1f} cm/s, {int(m['cumulative_samples'])} samples, {m['wall_s']:.0f} s"
        )
    print(
        f"train: {len(metrics)} iterations in {a.out} ({time.perf_counter() - t0:.0f} s this call)"
    )
    return 0


def _cmd_bundle(a: argparse.Namespace) -> int:
    from onboard.bundle import load_bundle, run_onnx
    from onboard.bundle_writer import write_bundle
    from onboard.robot.selection import SelectionRule
    from toolchain.export import quickstep_onnx

    if a.quickstep:
        q = json.loads(a.quickstep.read_text())
        u = np.asarray(q["u_bar_b"], dtype=np.float32)
        policy = quickstep_onnx(u)
        y = np.random.default_rng(0).normal(size=(64, 45)).astype(np.float32)
        if not np.allclose(run_onnx(policy, y), u[None, :], atol=1e-6):
            raise cli.UsageError("QuickStep ONNX does not reproduce the shape")
        controller, system, terrain = "quickstep", q["system"], q["terrain"]
        selection = q.get("selection")
        SelectionRule.from_dict(selection)  # refuse a bad rule before writing anything
    else:
        selection = None
        policy, run_cfg = _run_policy(a.run, a.iteration, a.average)
        controller = "gps-sync"
        system, terrain = str(run_cfg.get("system", "normal")), str(run_cfg.get("terrain", "flat"))
    evaluation = json.loads(a.evaluation.read_text())["summary"] if a.evaluation else {}
    classifier_report = (
        json.loads((a.classifier.parent / "report.json").read_text())
        if (a.classifier.parent / "report.json").exists()
        else {}
    )
    out = write_bundle(
        a.out,
        policy,
        a.classifier.read_bytes(),
        bar_length_m=BAR_LENGTH_M,
        controller=controller,
        system=system,
        terrain=terrain,
        evaluation=evaluation,
        classifier_report={
            k: classifier_report.get(k) for k in ("accuracy", "samples", "k", "onnx_equals_sklearn")
        },
        command="python -m toolchain " + " ".join(sys.argv[1:]),
        selection=selection,
    )
    load_bundle(out)
    print(f"bundle: wrote and verified {out}")
    return 0


def _add_run_policy_options(p: argparse.ArgumentParser) -> None:
    """``--iteration`` and ``--average``, which pick the policy of a ``--run`` (``_run_policy``)."""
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


def build_parser() -> argparse.ArgumentParser:
    from sim.perturb import Perturbation  # light: dataclasses and sim.errors

    p = cli.ArgumentParser(
        prog="python -m toolchain",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "-v", "--verbose", action="store_true", help="debug logging; tracebacks for errors"
    )
    sub = p.add_subparsers(dest="cmd", required=True)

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
        type=cli.existing_file,
        default=None,
        help="continue from an earlier QuickStep JSON",
    )
    q.add_argument(
        "--init-std",
        type=cli.number(0.0, 1.0),
        default=0.05,
        help="spread around --init, units of b",
    )
    q.add_argument("--out", type=Path, required=True, help="JSON file for the shape")
    q.set_defaults(fn=_cmd_quickstep)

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
        "--quickstep", type=cli.existing_file, required=True, help="QuickStep JSON to steer"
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
    st.add_argument("--seed-base", type=SEED, default=4_000_000, help="first validation seed")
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
    st.set_defaults(fn=_cmd_steer)

    e = sub.add_parser("eval", help="evaluate a controller with the paper's metrics")
    e.add_argument("--bundle", type=cli.bundle_dir, help="bundle directory")
    e.add_argument("--quickstep", type=cli.existing_file, help="QuickStep JSON from `quickstep`")
    e.add_argument(
        "--run",
        type=cli.existing_dir,
        help="training run directory (its policy.onnx; symmetry-off runs too)",
    )
    _add_run_policy_options(e)
    e.add_argument(
        "--seed-base",
        type=SEED,
        default=None,
        help="trial i resets with seed BASE + i (default 1,000,000: the seeds every result in "
        "results/ uses; pick another base for a validation set)",
    )
    e.add_argument(
        "--policy",
        type=cli.existing_file,
        help="a policy ONNX file (input y [n, 45], output u [n, 24], with symmetry reduction)",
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
    e.add_argument("--terrain", choices=TERRAINS, default="flat")
    e.add_argument("--terrain-seed", type=SEED, default=0)
    e.add_argument("--slope", type=cli.number(0.0, 45.0), default=25.0, help="ascent, degrees")
    e.add_argument("--trials", type=POSITIVE, default=64)
    e.add_argument("--seconds", type=cli.seconds, default=100.0)
    e.add_argument("--constant-heading", action="store_true", help="hardware-style task (Sec. 8.2)")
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
    e.add_argument(
        "--perturb",
        type=_perturb_pair,
        action="append",
        default=[],
        metavar="NAME=SCALE",
        help="a reality-gap perturbation of the simulated robot, repeatable (sim/perturb.py, "
        "docs/robustness.md): SCALE 0 off, 1 its nominal size, 2 twice that; NAME one of "
        + ", ".join(Perturbation.names()),
    )
    e.add_argument("--workers", type=WORKERS, default=None)
    e.add_argument("--no-progress", action="store_true")
    e.add_argument(
        "--out", type=Path, required=True, help="directory for table.md, results.json, tracks.png"
    )
    e.set_defaults(fn=_cmd_eval)

    k = sub.add_parser("knn", help="train the bottom-triangle kNN classifier and export it to ONNX")
    src = k.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--quickstep",
        type=cli.existing_file,
        help="QuickStep JSON whose rollouts give the training data",
    )
    src.add_argument(
        "--bundle",
        type=cli.existing_dir,
        help="a bundle whose policy's rollouts (true state, exploration noise) give the training "
        "data: the classifier for that policy's own way of rolling (results/onboard/README.md)",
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
    k.set_defaults(fn=_cmd_knn)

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
    t.set_defaults(fn=_cmd_train)
    b = sub.add_parser("bundle", help="package policy + classifier as a verified bundle")
    src = b.add_mutually_exclusive_group(required=True)
    src.add_argument("--quickstep", type=cli.existing_file, help="QuickStep JSON from `quickstep`")
    src.add_argument(
        "--run", type=cli.existing_dir, help="training run directory from `train` (its policy.onnx)"
    )
    _add_run_policy_options(b)
    b.add_argument(
        "--classifier", type=cli.existing_file, required=True, help="classifier.onnx from `knn`"
    )
    b.add_argument(
        "--evaluation", type=cli.existing_file, default=None, help="results.json from `eval`"
    )
    b.add_argument("--out", type=Path, required=True)
    b.set_defaults(fn=_cmd_bundle)
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if a.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if a.verbose:  # tracebacks for everything
        return int(a.fn(a))
    from onboard.errors import OnboardError
    from sim.errors import SimError

    return cli.run_main(
        "python -m toolchain",
        lambda: int(a.fn(a)),
        (OnboardError, SimError, OSError, ValueError, KeyError),
    )
