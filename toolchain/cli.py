"""``python -m toolchain`` (console script ``superball-toolchain``): the offline training CLI.

One thin handler per subcommand over the library (``toolchain.quickstep``, ``.steer``,
``.eval_job``, ``.knn``, ``.gps.run``, ``onboard.bundle_writer``); the arguments are in
``toolchain.cli_args``; ``main`` maps the library's errors to one line and an exit status.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from onboard import cli
from onboard.constants import BAR_LENGTH_M
from toolchain.cli_args import build_parser
from toolchain.runs import run_policy

if TYPE_CHECKING:  # the controllers import the simulator: not for --help
    from toolchain.controllers import ControllerSpec

log = logging.getLogger("toolchain")


_ARGV: list[str] = []  # the arguments `main` runs (sys.argv's, or the ones it was called with)


def _command_line() -> str:
    """The command as typed, for the records a command writes; quoted where an argument needs it
    (a ``--name`` with spaces), so the line runs again as it reads."""
    return "python -m toolchain " + shlex.join(_ARGV)


def _cmd_quickstep(a: argparse.Namespace) -> int:
    from sim.physics.worldspec import WorldSpec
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
        "command": _command_line(),
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1) + "\n")
    print(
        f"quickstep: wrote {a.out} (best {100 * max(h['best_m_s'] for h in history):.1f} cm/s on the search trials)"
    )
    return 0


def _cmd_steer(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sim.physics.worldspec import WorldSpec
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
        "command": _command_line(),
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


def controller_spec(a: argparse.Namespace) -> ControllerSpec:
    """The controller ``toolchain eval``'s options name (``cli.UsageError``: they do not)."""
    from toolchain import planner

    try:
        return planner.wrap(a, _stalled_spec(a))
    except ValueError as err:
        raise cli.UsageError(str(err)) from err


def _stalled_spec(a: argparse.Namespace) -> ControllerSpec:
    from toolchain.controllers import SimulatorSpec, WithStall

    spec = _base_spec(a)
    rule = getattr(a, "stall_kick", None)
    if rule is None:
        return spec
    if not isinstance(spec, SimulatorSpec):
        raise cli.UsageError(
            "--stall-kick runs on the simulator's state; with --onboard-sensing the service "
            "runs the bundle's own rule (toolchain bundle --stall-kick)"
        )
    return WithStall(rule, spec)


def _base_spec(a: argparse.Namespace) -> ControllerSpec:
    from toolchain.controllers import BundlePolicy, OnnxPolicy, QuickStepFile
    from toolchain.onboard_eval import OnboardSensing

    if getattr(a, "oracle", None) and not getattr(a, "onboard_sensing", False):
        raise cli.UsageError("--oracle needs --onboard-sensing")
    if getattr(a, "onboard_sensing", False):
        if not a.bundle:
            raise cli.UsageError("--onboard-sensing needs --bundle (the service runs bundles)")
        return OnboardSensing(str(a.bundle), a.debounce, tuple(a.oracle or ()))
    if a.bundle:
        return BundlePolicy(str(a.bundle))
    if a.quickstep:
        return QuickStepFile(str(a.quickstep))
    if getattr(a, "policy", None):
        for path in a.policy:
            if not path.is_file():
                raise cli.UsageError(f"no policy file {path}")
        if len(a.policy) == 1:
            return OnnxPolicy(a.policy[0].read_bytes())
        from toolchain.export import ensemble_policies

        try:
            return OnnxPolicy(ensemble_policies([p.read_bytes() for p in a.policy]))
        except ValueError as err:
            raise cli.UsageError(f"--policy: {err}") from err
    if a.run:
        policy, cfg = run_policy(a.run, a.iteration, a.average, a.ensemble)
        return OnnxPolicy(policy, symmetry=cfg.get("symmetry", True))
    raise cli.UsageError("give --bundle DIR, --quickstep JSON, --run DIR or --policy ONNX")


def _cmd_eval(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sim.physics.perturb import Perturbation
    from sim.physics.worldspec import WorldSpec
    from toolchain.eval_job import EvalJob, run_job, task_label, write_job

    if a.rough_field is not None and a.terrain != "rough":
        raise cli.UsageError("--rough-field needs --terrain rough")
    if a.mcap is not None:  # before any trial: a missing extra is one line, not a late failure
        from onboard.mcap_export import require_telemetry

        require_telemetry("toolchain eval --mcap")
    spec = controller_spec(a)
    try:
        perturb = Perturbation.from_pairs(a.perturb)
    except ValueError as err:
        raise cli.UsageError(f"--perturb: {err}") from err
    world = WorldSpec(
        system=a.system, terrain=a.terrain, terrain_seed=a.terrain_seed, slope_deg=a.slope,
        rough_slope_deg=a.rough_slope, rough_field=a.rough_field, perturb=perturb.pairs(),
    )  # fmt: skip
    job = EvalJob(spec, world, a.trials, a.seconds, a.seed_base, a.constant_heading)
    desc = f"eval {a.system}/{a.terrain}"
    with tqdm(total=a.trials, desc=desc, unit="trial", disable=a.no_progress) as bar:
        run = run_job(job, a.workers, on_trial=lambda: bar.update(1))
    if not run.results:
        print("eval: interrupted before any trial finished; nothing written", file=sys.stderr)
        return 130
    source = a.bundle or a.run or (a.policy[0] if a.policy else None) or a.quickstep
    name = a.name or (Path(source).name if a.bundle or a.run else Path(source).stem)
    name_of_base = name
    if a.policy and len(a.policy) > 1 and not a.name:
        name = f"ensemble of {len(a.policy)}"
    if a.planner and not a.name:
        name = f"planner {a.planner_iterations}x{a.planner} h{a.planner_horizon}"
        name += f"/{a.planner_replan} around {name_of_base}"
    task = task_label(job, run, a.onboard_sensing, a.oracle, perturb)
    command = _command_line()
    row, doc = write_job(
        a.out, job, run, name, f"{a.train_system or '?'}→{a.system}", task, perturb, command
    )
    _print_eval(a, row, doc)
    if a.mcap is not None and not run.interrupted:
        from toolchain.trial_mcap import write_trial_mcaps

        write_trial_mcaps(job, run.results, a.mcap_trials, a.mcap)
    if run.interrupted:
        print(
            f"eval: interrupted; the {len(run.results)} finished trials are in {a.out}",
            file=sys.stderr,
        )
        return 130
    return 0


def _print_eval(a: argparse.Namespace, row: str, doc: dict[str, Any]) -> None:
    from toolchain.evaluate import TABLE_HEADER

    s = doc["summary"]
    print(TABLE_HEADER)
    print(row)
    if a.constant_heading:
        print(
            f"constant heading: distance {s['distance_m']['mean']:.2f} ± {s['distance_m']['std']:.2f} m, "
            f"speed {100 * s['distance_m']['mean'] / a.seconds:.1f} cm/s, drift {s['drift_deg']['mean']:.1f} ± {s['drift_deg']['std']:.1f} deg"
        )
    if "ascent" in doc:
        from toolchain import ascent

        print(f"ascent {a.slope:g} deg: {ascent.line(doc['ascent'])}")
    print(f"eval: trials={doc['trials']} wall_s={doc['wall_s']:.0f} out={a.out}")


def _cmd_knn(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sim.physics.worldspec import WorldSpec
    from toolchain import knn

    if a.bundle:  # the classifier for this bundle, trained on its own policy's rollouts
        from toolchain.controllers import BundlePolicy

        source = knn.Source(controller=BundlePolicy(str(a.bundle)))
    else:
        q = json.loads(a.quickstep.read_text())
        source = knn.Source(u_bar=np.asarray(q["u_bar_b"]), selection=q.get("selection"))
    t0 = time.perf_counter()
    with tqdm(
        total=a.train_rollouts + a.test_rollouts,
        desc="kNN rollouts",
        unit="rollout",
        disable=a.no_progress,
    ) as bar:
        blob, rep = knn.build_classifier(
            WorldSpec(system=a.system, terrain=a.terrain), source,
            knn.Plan(a.train_rollouts, a.test_rollouts, a.seconds, a.subsample, a.k, a.weights),
            a.workers, bar,
        )  # fmt: skip
    rep["wall_s"] = round(time.perf_counter() - t0, 1)
    rep["command"] = _command_line()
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
    from onboard.bundle import Manifest, load_bundle, run_onnx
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
    elif a.policy:
        from toolchain.export import ensemble_policies

        selection = None
        blobs = [p.read_bytes() for p in a.policy]
        policy = blobs[0] if len(blobs) == 1 else ensemble_policies(blobs)
        controller, system, terrain = "gps-sync", a.train_system, a.train_terrain
    else:
        selection = None
        policy, run_cfg = run_policy(a.run, a.iteration, a.average, a.ensemble)
        controller = "gps-sync"
        system, terrain = str(run_cfg.get("system", "normal")), str(run_cfg.get("terrain", "flat"))
    evaluation = json.loads(a.evaluation.read_text())["summary"] if a.evaluation else {}
    # the classifier's report: from `knn`'s report.json beside it, or from the bundle it is in
    here = a.classifier.parent
    classifier_report = (
        json.loads((here / "report.json").read_text())
        if (here / "report.json").exists()
        else json.loads((here / "manifest.json").read_text()).get("classifier_report", {})
        if (here / "manifest.json").exists()
        else {}
    )
    try:
        manifest = Manifest(
            BAR_LENGTH_M,
            controller=controller,
            system=system,
            terrain=terrain,
            selection=SelectionRule.from_dict(selection),
            stall=a.stall_kick,
        )
        out = write_bundle(
            a.out,
            policy,
            a.classifier.read_bytes(),
            manifest,
            evaluation=evaluation,
            classifier_report={
                k: classifier_report.get(k)
                for k in ("accuracy", "samples", "k", "onnx_equals_sklearn")
            },
            command=_command_line(),
        )
    except ValueError as err:  # a policy the service cannot run
        raise cli.UsageError(f"bundle: {err}") from err
    load_bundle(out)
    print(f"bundle: wrote and verified {out}")
    return 0


def _cmd_results(a: argparse.Namespace) -> int:
    from toolchain import results_cmd

    return results_cmd.run(a, main)  # a row's command runs through this CLI


HANDLERS: dict[str, Callable[[argparse.Namespace], int]] = {
    "quickstep": _cmd_quickstep,
    "steer": _cmd_steer,
    "eval": _cmd_eval,
    "knn": _cmd_knn,
    "train": _cmd_train,
    "bundle": _cmd_bundle,
    "results": _cmd_results,
}


def main(argv: list[str] | None = None) -> int:
    from toolchain import backend
    from toolchain.cli_args import backend_from_args

    p = build_parser(HANDLERS)
    _ARGV[:] = sys.argv[1:] if argv is None else argv
    a = p.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if a.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        backend.configure(backend_from_args(a))
    except ValueError as err:
        p.error(str(err))
    if a.verbose:  # tracebacks for everything
        return int(a.fn(a))
    from onboard.errors import OnboardError
    from sim.physics.errors import SimError

    return cli.run_main(
        "python -m toolchain",
        lambda: int(a.fn(a)),
        (OnboardError, SimError, OSError, ValueError, KeyError),
    )
