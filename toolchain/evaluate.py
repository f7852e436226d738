"""The paper's evaluation (Sec. 6.1, 7): waypoint hits and misses, forward and lateral speed,
Lambda->Lambda share of face transitions; a constant-heading task as in the hardware trials.

A Lambda->Lambda transition is counted whenever the true bottom face changes between two Lambda
faces. To tell a real traverse from face flicker during a tip (the paper's QuickStep has none by
construction, Secs. 6.6 and 7.1), each trial also records how many control steps the robot
stayed on the Lambda face each such transition entered, and how many of them were a flicker: a
visit shorter than ``FLICKER_STEPS`` that went back to the face it came from.

Forward speed: the CoM's ground-plane velocity along the direction to the active waypoint;
lateral: the component across it (signed, so its mean is ~0 and its spread shows weaving).
Both in cm/s, averaged over the trial's control steps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from onboard.robot.topology import LAMBDA, topology
from sim.physics.episode import Episode, Step
from sim.physics.errors import SimulationDiverged
from sim.physics.waypoints import along_and_drift
from toolchain import seeds
from toolchain.controllers import Controller

FLICKER_STEPS = 3  # control steps (0.3 s): a shorter visit that returns is a flicker, not a roll


@dataclass(frozen=True)
class TrialResult:
    seed: int
    hits: int
    misses: int
    forward_cm_s: float
    lateral_cm_s: float
    lateral_abs_cm_s: float
    transitions: int
    lambda_lambda: int
    duration_s: float
    diverged: bool
    # constant-heading task
    distance_m: float
    drift_deg: float
    track_xy: list[list[float]]
    waypoints_hit: list[int]
    waypoints_missed: list[int]
    # control steps on the Lambda face each Lambda->Lambda transition entered (the last visit of a
    # trial is cut off by its end), and how many of those transitions were flickers
    lambda_lambda_dwell_steps: list[int]
    lambda_lambda_flicker: int
    # onboard sensing (toolchain.onboard_eval): control ticks with a debounced face, and how many
    # of those had a face other than the true bottom face; 0 for the true-state controllers
    face_ticks: int = 0
    face_wrong: int = 0
    # stall kicks the controller started (onboard.robot.stall); 0 without a stall rule
    kicks: int = 0
    # what the controller reports of itself (its ``stats()``: the planner's budget and
    # prediction, toolchain.planner); empty for the others, and then left out of ``as_dict``
    controller_stats: dict[str, float] = field(default_factory=dict)

    @property
    def lambda_lambda_share(self) -> float:
        return self.lambda_lambda / self.transitions if self.transitions else 0.0

    def as_dict(self) -> dict[str, object]:
        d = asdict(self)
        if not d["controller_stats"]:
            del d["controller_stats"]
        d["lambda_lambda_share"] = self.lambda_lambda_share
        return d


def lambda_lambda_visits(
    faces: list[int], entered: list[int], end: int, face_type: np.ndarray
) -> tuple[int, list[int], int]:
    """Of a trial's face sequence ``faces`` (visit i began at control step ``entered[i]``; the
    trial ended at step ``end``): the number of Lambda->Lambda transitions, the steps spent on the
    Lambda face each one entered, and how many were flickers (module docstring)."""
    kinds = face_type[np.array(faces)]
    is_ll = np.flatnonzero((kinds[1:] == LAMBDA) & (kinds[:-1] == LAMBDA))
    visit = np.diff(np.append(entered, end))
    dwell = [int(visit[i + 1]) for i in is_ll]
    flicker = sum(
        1
        for i in is_ll
        if i + 2 < len(faces) and faces[i + 2] == faces[i] and visit[i + 1] < FLICKER_STEPS
    )
    return len(is_ll), dwell, flicker


def control_step(ep: Episode, ctrl: Controller, step: Step, goal: np.ndarray, periods: int) -> Step:
    """The controller's decision on ``step`` held for one control step; a controller with its
    own sensor rate (``toolchain.onboard_eval``: ``periods`` > 1) senses after each part."""
    target = ctrl.decide(step, goal).target_rest_m
    if periods == 1:
        return ep.step(target)
    for _ in range(periods):
        step = ep.step(target, physics_steps=ep.cfg.substeps // periods)
        ctrl.sense(step)
    return step


def run_trial(
    ep: Episode,
    ctrl: Controller,
    seed: int,
    duration_s: float,
    constant_heading: bool = False,
    heading_rad: float = 0.0,
    uphill: bool | None = None,
    on_step: Callable[[Step], None] | None = None,
) -> TrialResult:
    """One trial: reset with ``seed``, run ``ctrl`` for ``duration_s`` or until every waypoint
    is hit or missed, score it. ``uphill``: the Ascent task (``sim.physics.waypoints.uphill_path``);
    None: the terrain's own task (``Episode.reset``). ``on_step(step)`` sees the reset step and
    each control step's (``toolchain.trial_mcap`` records a trial so)."""
    topo = topology()
    head = heading_rad if constant_heading else None
    step = ep.reset(seed, heading_rad=head, constant_heading=constant_heading, uphill=uphill)
    ctrl.reset()
    if on_step is not None:
        on_step(step)
    start = step.truth.com_m[:2].copy()
    fwd, lat = [], []
    faces = [step.truth.bottom_face]
    entered = [0]  # control step each face visit began
    track = [start.tolist()]
    n = round(duration_s / ep.cfg.control_dt_s)
    periods = ctrl.sensor_periods
    if ep.cfg.substeps % periods:
        raise ValueError(f"{ep.cfg.substeps} physics steps do not split into {periods} periods")
    diverged = False
    for k in range(n):
        g = ep.goal_direction()
        if constant_heading:
            g = np.array([np.cos(heading_rad), np.sin(heading_rad)])
        try:
            step = control_step(ep, ctrl, step, g, periods)
        except SimulationDiverged:
            diverged = True
            break
        if on_step is not None:
            on_step(step)
        v = step.truth.com_vel_m_s[:2]
        fwd.append(float(v @ g))
        lat.append(float(v[0] * -g[1] + v[1] * g[0]))
        if step.truth.bottom_face != faces[-1]:
            faces.append(step.truth.bottom_face)
            entered.append(k + 1)
        track.append(step.truth.com_m[:2].tolist())
        if ep.tracker.finished:
            break
    ll, dwell, flicker = lambda_lambda_visits(faces, entered, len(track) - 1, topo.face_type)
    along, drift = along_and_drift(np.array(track[-1]) - start, heading_rad)
    ev = ep.tracker.events
    stats = ctrl.stats()
    return TrialResult(
        seed=seed,
        hits=ep.tracker.hits,
        misses=ep.tracker.misses,
        forward_cm_s=100 * float(np.mean(fwd)) if fwd else 0.0,
        lateral_cm_s=100 * float(np.mean(lat)) if lat else 0.0,
        lateral_abs_cm_s=100 * float(np.mean(np.abs(lat))) if lat else 0.0,
        transitions=len(faces) - 1,
        lambda_lambda=ll,
        duration_s=ep.time_s,
        diverged=diverged,
        distance_m=along,
        drift_deg=drift,
        track_xy=track[::5],
        waypoints_hit=[i for _, i, e in ev if e == "hit"],
        waypoints_missed=[i for _, i, e in ev if e == "miss"],
        lambda_lambda_dwell_steps=dwell,
        lambda_lambda_flicker=flicker,
        face_ticks=stats.face_ticks,
        face_wrong=stats.face_wrong,
        kicks=stats.kicks,
        controller_stats=dict(stats.extra),
    )


def summarise(results: list[TrialResult]) -> dict[str, dict[str, float]]:
    """Mean and 1 sigma of each metric over trials."""
    keys = [
        "hits",
        "misses",
        "forward_cm_s",
        "lateral_cm_s",
        "lateral_abs_cm_s",
        "distance_m",
        "drift_deg",
    ]
    out: dict[str, dict[str, float]] = {}
    for k in keys:
        x = np.array([getattr(r, k) for r in results], dtype=float)
        out[k] = {"mean": float(x.mean()), "std": float(x.std())}
    tr = sum(r.transitions for r in results)
    out["lambda_lambda_share"] = {
        "mean": sum(r.lambda_lambda for r in results) / tr if tr else 0.0,
        "std": 0.0,
    }
    dwell = [d for r in results for d in r.lambda_lambda_dwell_steps]
    ll = sum(r.lambda_lambda for r in results)
    out["lambda_lambda_flicker_share"] = {
        "mean": sum(r.lambda_lambda_flicker for r in results) / ll if ll else 0.0,
        "std": 0.0,
    }
    # control steps on the Lambda face a Lambda->Lambda transition entered (single numbers)
    out["lambda_lambda_dwell_median_steps"] = {
        "mean": float(np.median(dwell)) if dwell else 0.0,
        "std": 0.0,
    }
    out["lambda_lambda_dwell_min_steps"] = {"mean": float(min(dwell, default=0)), "std": 0.0}
    out["diverged"] = {"mean": float(sum(r.diverged for r in results)), "std": 0.0}
    ticks = sum(r.face_ticks for r in results)
    if ticks:  # onboard sensing: the share of ticks on a wrongly estimated bottom face
        out["face_wrong_share"] = {
            "mean": sum(r.face_wrong for r in results) / ticks,
            "std": 0.0,
        }
    if any(r.kicks for r in results):  # stall recovery: kicks per trial
        x = np.array([r.kicks for r in results], dtype=float)
        out["stall_kicks"] = {"mean": float(x.mean()), "std": float(x.std())}
    return out


EVAL_SEED_BASE = seeds.STANDARD  # trial i of every evaluation uses reset seed EVAL_SEED_BASE + i


def eval_seeds(trials: int, base: int | None = None) -> list[int]:
    return [(EVAL_SEED_BASE if base is None else base) + i for i in range(trials)]


def table_row(name: str, train_test: str, s: dict[str, dict[str, float]]) -> str:
    def pm(k: str, f: str = "{:.1f}") -> str:
        return f"{f.format(s[k]['mean'])} ± {f.format(s[k]['std'])}"

    return (
        f"| {name} | {train_test} | {pm('hits')} | {pm('misses')} | {pm('forward_cm_s')} | "
        f"{pm('lateral_cm_s')} | {100 * s['lambda_lambda_share']['mean']:.1f} % |"
    )


TABLE_HEADER = (
    "| controller | train→test | hits | misses | forward (cm/s) | lateral (cm/s) | Λ→Λ |\n"
    "|---|---|---|---|---|---|---|"
)


def plot_tracks(
    results: list[TrialResult], waypoints: list[np.ndarray], out: Any, title: str, n: int = 16
) -> None:
    """Ground tracks with waypoints (paper Fig. 18): hit green, missed red, not reached grey."""
    from onboard.plotting import pyplot, save_compact

    plt = pyplot()

    k = min(n, len(results))
    cols = 4
    rows = int(np.ceil(k / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax, r, wp in zip(axes.ravel(), results[:k], waypoints[:k], strict=False):
        tr = np.array(r.track_xy)
        last = max([*r.waypoints_hit, *r.waypoints_missed, -1]) + 2
        shown = wp[: max(last, 2)]
        ax.plot(shown[:, 0], shown[:, 1], ":", color="0.7", lw=0.8)
        if r.waypoints_hit:
            ax.scatter(*wp[r.waypoints_hit].T, s=14, color="tab:green", label="hit", zorder=3)
        if r.waypoints_missed:
            ax.scatter(
                *wp[r.waypoints_missed].T,
                s=22,
                color="tab:red",
                marker="x",
                label="missed",
                zorder=3,
            )
        ax.plot(tr[:, 0], tr[:, 1], "k-", lw=1)
        ax.plot(*tr[0], "ko", ms=4)
        ax.set_title(f"seed {r.seed}: {r.hits} hit, {r.misses} missed", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=6)
    for ax in axes.ravel()[k:]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("x (m)", fontsize=7)
    for ax in axes[:, 0]:
        ax.set_ylabel("y (m)", fontsize=7)
    from matplotlib.lines import Line2D

    fig.legend(
        handles=[
            Line2D([], [], color="k", lw=1, label="CoM track"),
            Line2D([], [], color="k", marker="o", ls="", ms=4, label="start"),
            Line2D([], [], color="0.7", ls=":", label="waypoint sequence"),
            Line2D([], [], color="tab:green", marker="o", ls="", label="waypoint hit"),
            Line2D([], [], color="tab:red", marker="x", ls="", label="waypoint missed"),
        ],
        loc="lower center", ncol=5, fontsize=8, frameon=False,
    )  # fmt: skip
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    save_compact(fig, out)  # a new evaluation folder stays within its budget (docs/results.md)
    plt.close(fig)
