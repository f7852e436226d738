"""GPS-SyNC training runs: ``python -m toolchain train --config configs/gps-flat-normal.toml``.

A run directory holds (format in ``docs/training.md``):

* ``config.toml``: the experiment's configuration, copied at the start; a resumed run must match
  it except for ``iterations`` (raise it to extend a finished run);
* ``metrics.jsonl``: one JSON line per finished iteration (sample cost as in Fig. 16, C-step and
  S-step statistics, timings, cumulative samples and wall time);
* ``checkpoint.pt``: network weights and the number of finished iterations, written atomically
  after every iteration; a killed run restarted with the same command continues from it, and
  since every iteration's rollout seeds derive from (seed, iteration) it continues the same curve;
* ``policy.onnx`` (the latest policy), ``policy-NNN.onnx`` (after iteration NNN) and
  ``curve.png`` (the training curve);
* ``backend.jsonl``: one line per start or resume, where its iterations ran (``local`` and its
  worker processes, or ``ray``, its address and actors; ``toolchain.backend``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import tomllib
from pathlib import Path
from typing import Any

from onboard.provenance import provenance
from onboard.schema import ConfigError, Count, convert
from sim.physics.terrain import ROUGH_MEAN_SLOPE_DEG
from sim.physics.worldspec import WORLD_KEYS, WorldSpec
from toolchain import runs
from toolchain.gps.config import GpsConfig
from toolchain.gps.train import GpsState
from toolchain.store import resolve

RUN_FORMAT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A training config: the world its rollouts run in (``sim.physics.worldspec.WorldSpec``,
    written as top-level keys), the run's own keys, and the GPS settings."""

    world: WorldSpec = dataclasses.field(default_factory=WorldSpec)
    iterations: Count = 5
    workers: Count | None = None
    gps: GpsConfig = dataclasses.field(default_factory=GpsConfig)


@dataclasses.dataclass(frozen=True)
class _RunKeys:
    """The experiment TOML's own keys, besides the world's (``WORLD_KEYS``); every other
    top-level key is a ``GpsConfig`` field (the C-step's in ``[cstep]``)."""

    iterations: Count = 5
    workers: Count | None = None


def parse_experiment(text: str, source: str = "") -> Experiment:
    """TOML -> ``Experiment`` (``onboard.schema``: types, ranges, unknown keys); a
    ``ConfigError`` names the key. Checked before a run directory is made."""
    prefix = f"{source}: " if source else ""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{prefix}not valid TOML ({err})") from None
    run_keys = {f.name for f in dataclasses.fields(_RunKeys)}
    gps_keys = {f.name for f in dataclasses.fields(GpsConfig)}
    unknown = sorted(set(doc) - run_keys - gps_keys - WORLD_KEYS)
    if unknown:
        known = ", ".join(sorted(run_keys | gps_keys | WORLD_KEYS))
        raise ConfigError(f"{prefix}unknown key {unknown[0]!r} (known: {known})")
    world = WorldSpec.from_toml({k: v for k, v in doc.items() if k in WORLD_KEYS}, source)
    run = convert({k: v for k, v in doc.items() if k in run_keys}, _RunKeys, source)
    gps = convert({k: v for k, v in doc.items() if k in gps_keys}, GpsConfig, source)
    return Experiment(world=world, iterations=run.iterations, workers=run.workers, gps=gps)


def for_layout(net: Any, layout: int) -> Any:
    """A start network for a run of observation ``layout``: as it is, or, from layout 1,
    widened with zero weights on the inputs the layout adds (it starts as the same policy)."""
    from onboard.robot.layout import OBS_DIM, OBS_DIMS

    want = OBS_DIMS[layout]
    if net.obs_dim == want:
        return net
    if net.obs_dim != OBS_DIM:
        raise ValueError(
            f"init_checkpoint reads {net.obs_dim} inputs; a layout {layout} run ({want} inputs) "
            f"starts from its own layout or from layout 1 ({OBS_DIM})"
        )
    return net.widened(want)


def _save_checkpoint(
    path: Path, net: Any, finished: int, elapsed_s: float, state: GpsState | None = None
) -> None:
    import torch

    tmp = path.with_suffix(".tmp")
    ck = {
        "format": RUN_FORMAT_VERSION,
        "finished_iterations": finished,
        "elapsed_s": elapsed_s,
        "state_dict": net.state_dict(),
    }
    if state is not None:
        ck["gps_state"] = state.as_dict()
    torch.save(ck, tmp)
    os.replace(tmp, path)


def _load_checkpoint(path: Path) -> tuple[Any, int, float, GpsState | None]:
    """The network, the finished iterations, the seconds they took, and the state the last one
    handed on (None in a checkpoint written before it was kept)."""
    import torch

    from toolchain.gps.policy_net import PolicyNet

    ck = torch.load(path, weights_only=True)
    if ck.get("format") != RUN_FORMAT_VERSION:
        raise ValueError(
            f"{path}: checkpoint format {ck.get('format')!r}, expected {RUN_FORMAT_VERSION}"
        )
    net = PolicyNet(PolicyNet.dim_of(ck["state_dict"]))
    net.load_state_dict(ck["state_dict"])
    state = GpsState(**ck["gps_state"]) if "gps_state" in ck else None
    return net, int(ck["finished_iterations"]), float(ck["elapsed_s"]), state


def _record_backend(out: Path, from_iteration: int, workers: int | None) -> None:
    """Append where this start or resume runs its iterations to ``backend.jsonl``."""
    from toolchain import backend
    from toolchain.pool import default_workers

    cfg = backend.current()
    line = {"from_iteration": from_iteration, **cfg.describe()}
    if cfg.kind == "local":
        line["workers"] = workers or default_workers()
    else:  # the actors it will make, and the cluster's nodes
        from toolchain import ray_backend

        line |= ray_backend.describe(cfg)
    with (out / runs.BACKENDS).open("a") as f:
        f.write(json.dumps(line) + "\n")


def load_init(path: Path) -> Any:
    """The network a fine-tuning run starts from: another run's ``checkpoint.pt`` (its latest
    network) or one of its ``policy-NNN.onnx`` files (that iteration's network; the ONNX
    initializers are the network's state_dict, ``export_onnx``)."""
    if path.suffix != ".onnx":
        return _load_checkpoint(path)[0]
    import onnx
    import torch
    from onnx import numpy_helper

    from toolchain.gps.policy_net import PolicyNet

    weights = {
        i.name: torch.as_tensor(numpy_helper.to_array(i).copy())
        for i in onnx.load(path).graph.initializer
    }
    try:
        net = PolicyNet(PolicyNet.dim_of(weights))
        net.load_state_dict(weights)
    except (RuntimeError, KeyError) as err:  # another network's file: names or shapes differ
        raise ValueError(f"{path}: not a policy of this network ({err})") from None
    return net


def plot_curve(metrics: list[dict[str, float]], out: Path, title: str) -> None:
    """The learning curve as in the paper's Fig. 16: the average sample cost (Eq. 15) against
    the samples used and against the wall time, and the mean speed toward the waypoint."""
    from onboard.plotting import pyplot

    plt = pyplot()

    k = [m["cumulative_samples"] / 1000 for m in metrics]
    minutes = [m["wall_s"] / 60 for m in metrics]
    cost = [m["sample_cost"] for m in metrics]
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].plot(k, cost, "o-")
    ax[0].set_xlabel("samples, thousands")
    ax[0].set_ylabel("average sample cost (Eq. 15)")
    ax[1].plot(minutes, cost, "o-")
    ax[1].set_xlabel("wall time, min (this machine)")
    ax[1].set_ylabel("average sample cost (Eq. 15)")
    ax[2].plot(k, [m["speed_to_goal_cm_s"] for m in metrics], "o-")
    ax[2].set_xlabel("samples, thousands")
    ax[2].set_ylabel("speed toward the waypoint, cm/s")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title + " (rollouts with exploration noise)")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def _without_iterations(text: str) -> dict[str, Any]:
    """A config as resuming compares it: parsed, without ``iterations``, and with its starting
    points as the files they name (``run:ID@N`` and the path it stands for are the same start)."""
    doc = tomllib.loads(text)
    doc.pop("iterations", None)
    return _starts_resolved(doc)


def _starts_resolved(doc: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in doc.items():
        if isinstance(v, dict):
            v = _starts_resolved(v)
        elif k in ("init_checkpoint", "init_quickstep") and isinstance(v, str) and v:
            try:
                v = str(resolve(v).resolve())
            except ValueError:  # a start that is gone: compared as written
                pass
        out[k] = v
    return out


def train_run(
    config_text: str,
    out: Path,
    progress: bool = True,
    stop_after: int | None = None,
    source: str = "",
) -> list[dict[str, float]]:
    """Run (or resume) the experiment in ``out``; returns all iterations' metrics. A config that
    does not parse (``source``: its file name, for the message) is refused before ``out`` is
    made."""
    from tqdm import tqdm

    from toolchain.gps.train import iteration

    exp = parse_experiment(config_text, source)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path, ck_path, metrics_path = (
        out / runs.CONFIG,
        out / runs.CHECKPOINT,
        out / runs.METRICS,
    )
    net, done, elapsed, state = None, 0, 0.0, None
    if ck_path.exists():
        if _without_iterations(cfg_path.read_text()) != _without_iterations(config_text):
            raise ValueError(
                f"{out} holds a run with another config.toml (only `iterations` may change, "
                "to extend a run): use a new --out"
            )
        cfg_path.write_text(config_text)
        net, done, elapsed, state = _load_checkpoint(ck_path)
    else:
        cfg_path.write_text(config_text)
        metrics_path.unlink(missing_ok=True)
        if exp.gps.init_checkpoint:  # fine-tuning: another run's network, this run's iterations
            net = for_layout(
                load_init(resolve(exp.gps.init_checkpoint)), exp.gps.observation_layout
            )
    metrics = (
        [json.loads(x) for x in metrics_path.read_text().splitlines()]
        if metrics_path.exists()
        else []
    )
    metrics = metrics[:done]  # an iteration killed after its line but before its checkpoint
    if state is None and metrics:  # a checkpoint from before the state was kept
        state = GpsState.after(metrics[-1])
    metrics_path.write_text("".join(json.dumps(m) + "\n" for m in metrics))
    _record_backend(out, done, exp.workers)
    world = exp.world
    todo = range(
        done, exp.iterations if stop_after is None else min(exp.iterations, done + stop_after)
    )
    with tqdm(
        total=exp.iterations, desc="GPS-SyNC", unit="iteration", disable=not progress,
        initial=done,
    ) as bar:  # fmt: skip
        for it in todo:
            t0 = time.perf_counter()

            def phase(name: str, it: int = it) -> None:  # which part of the iteration runs
                bar.set_postfix_str(f"iteration {it}: {name}")

            net, m = iteration(world, net, it, exp.gps, exp.workers, state, on_phase=phase)
            state = GpsState.after(m)
            elapsed += time.perf_counter() - t0
            m["cumulative_samples"] = (metrics[-1]["cumulative_samples"] if metrics else 0.0) + m[
                "samples"
            ]
            m["wall_s"] = elapsed
            metrics.append(m)
            _write_iteration(out, exp, metrics, net, it, elapsed, state)
            bar.update(1)
    return metrics


def _write_iteration(
    out: Path,
    exp: Experiment,
    metrics: list[dict[str, float]],
    net: Any,
    it: int,
    elapsed: float,
    state: GpsState,
) -> None:
    """Iteration ``it``'s files in the run folder: its metrics line (with what made it), its
    policy (kept per iteration, for evaluations) as the latest too, the checkpoint, the curve."""
    from toolchain.gps.policy_net import export_onnx

    # what made it (onboard.provenance); the rollouts' seeds are 10,000,000 + 100,000 seed +
    # 1,000 iteration + i (toolchain.gps.train)
    record = {**metrics[-1], "provenance": provenance(training_seed=exp.gps.seed)}
    with (out / runs.METRICS).open("a") as f:
        f.write(json.dumps(record) + "\n")
    blob = export_onnx(net)
    (out / runs.policy_name(it)).write_bytes(blob)  # each iteration's, for evaluations
    (out / runs.LATEST_POLICY).write_bytes(blob)
    _save_checkpoint(out / runs.CHECKPOINT, net, it + 1, elapsed, state)
    plot_curve(metrics, out / runs.CURVE, curve_title(exp))


def curve_title(exp: Experiment) -> str:
    """The learning curve's title: system and terrain, a gentler Rough's mean facet slope, the
    Ascent's incline."""
    w = exp.world
    title = f"GPS-SyNC {w.system}/{w.terrain}"
    if w.terrain == "rough" and w.rough_slope_deg != ROUGH_MEAN_SLOPE_DEG:
        title += f" (mean facet slope {w.rough_slope_deg:g} degrees)"
    if w.terrain == "rough" and w.rough_field is not None:
        spacing, corr, fine = w.rough_field
        title += f" (field: {spacing:g} m grid, {corr:g} m correlation, 0.25 m share {fine:g})"
    if w.terrain == "ascent":
        title += f" ({w.slope_deg:g} degrees)"
    return title
