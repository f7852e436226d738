"""What a hardware-in-the-loop run (``sim.hil``) reports: the ground track's distance, speed and
drift along the commanded heading, the service's holds and setpoint error from its telemetry,
the run as MCAP with the true state, and the track as a plot."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard.mcap_export import Truth
from onboard.telemetry import latest_run
from sim.hardware.robot_bus import PERIOD_S
from sim.physics.waypoints import along_and_drift


@dataclass(frozen=True)
class HilResult:
    distance_m: float
    speed_cm_s: float
    drift_deg: float
    seconds: float
    ticks: int
    overruns: int
    track_xy: list[list[float]]
    heading_world_rad: float
    rest_rms_error_m: float  # service's commanded rest lengths vs the true ones (all ticks, cables)
    service: dict[str, Any]
    hold_ticks: int = 0  # control ticks the service spent in safe hold (telemetry)
    hold_faults: tuple[str, ...] = ()  # the faults it held for, each once, first first

    def line(self) -> str:
        why = f" held_for={','.join(self.hold_faults)}" if self.hold_faults else ""
        return (
            f"distance_m={self.distance_m:.2f} speed_cm_s={self.speed_cm_s:.1f} drift_deg={self.drift_deg:.1f} "
            f"ticks={self.ticks} held={self.hold_ticks}{why} "
            f"pid_ticks={int(self.service.get('ticks', 0))} pid_overruns={self.overruns}"
        )


def result(
    track: list[list[float]],
    start: np.ndarray,
    heading_world: float,
    seconds: float,
    summary: dict[str, Any],
    rest_rms_error_m: float,
) -> HilResult:
    """Distance along the commanded heading, speed and drift from the ground track."""
    along, drift = along_and_drift(np.array(track[-1]) - start, heading_world)
    return HilResult(
        along,
        100 * along / seconds,
        drift,
        seconds,
        int(summary.get("control_ticks", 0)),
        int(summary.get("overruns", 0)),
        track[::10],
        heading_world,
        rest_rms_error_m,
        summary,
    )


def holds(telemetry_dir: Path) -> dict[str, Any]:
    """The control ticks of the newest run the service held, and the faults it held for."""
    n, faults = 0, {}
    try:
        lines = (latest_run(telemetry_dir) / "ticks.jsonl").read_text().splitlines()
    except OSError:
        return {}
    for line in lines:
        rec = json.loads(line)
        if rec.get("hold"):
            n += 1
            faults.update(dict.fromkeys(str(f).split(":")[0] for f in rec.get("faults") or ()))
    return {"hold_ticks": n, "hold_faults": tuple(faults)}


def setpoint_error(telemetry_dir: Path, truth_rest: dict[int, np.ndarray]) -> float:
    """RMS of (the service's commanded rest length - the robot's true rest length) over every
    control tick and cable of the newest run: what a calibration error costs
    (``docs/calibration.md``)."""
    errs = []
    try:
        lines = (latest_run(telemetry_dir) / "ticks.jsonl").read_text().splitlines()
    except OSError:
        return float("nan")
    for line in lines:
        rec = json.loads(line)
        sp = rec.get("setpoint_m")
        truth = truth_rest.get(round(rec["t"] / PERIOD_S))
        if sp is not None and truth is not None and not rec.get("hold"):
            errs.append(np.asarray(sp) - truth)
    return float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan")


def write_mcap(
    out: Path,
    truth_rest: dict[int, np.ndarray],
    poses: dict[int, tuple[np.ndarray, int]],
    scene: Truth,
) -> None:
    """``out/run.mcap``: the service's newest run with the true state a tick."""
    from onboard.mcap_export import export_run

    periods = sorted(set(truth_rest) & set(poses))
    truth = dataclasses.replace(
        scene,
        t_s=np.array([k * PERIOD_S for k in periods]),
        node_pos_m=np.array([poses[k][0] for k in periods]),
        rest_m=np.array([truth_rest[k] for k in periods]),
        bottom_face=np.array([poses[k][1] for k in periods]),
    )
    export_run(latest_run(out / "telemetry"), out / "run.mcap", truth)


def empty_scene(heading_rad: float, rest_range_m: tuple[float, float]) -> Truth:
    """The MCAP scene's constants, its per-tick arrays still empty (``write_mcap`` fills them)."""
    return Truth(np.zeros(0), np.zeros((0, 12, 3)), np.zeros((0, 24)), heading_rad=heading_rad,
                 rest_range_m=rest_range_m)  # fmt: skip


def save(res: HilResult, out: Path, start: np.ndarray, title: str) -> None:
    """``out/result.json`` and ``out/ground_track.png``."""
    (out / "result.json").write_text(json.dumps(res.__dict__, indent=1) + "\n")
    plot_track(res, start, out / "ground_track.png", title)


def plot_track(res: HilResult, start: np.ndarray, path: Path, title: str) -> None:
    from onboard.plotting import pyplot

    plt = pyplot()

    tr = np.array(res.track_xy)
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(tr[:, 0], tr[:, 1], "k-", lw=1.2, label="CoM track")
    ax.plot(*start, "ko", label="start")
    L = max(1.0, abs(res.distance_m) * 1.2)
    tip = start + L * np.array([math.cos(res.heading_world_rad), math.sin(res.heading_world_rad)])
    # the heading as a plotted line (so the axes' limits include it) with an arrow head on it
    ax.plot(*np.array([start, tip]).T, color="tab:blue", lw=1, label="commanded heading")
    ax.annotate(
        "", xy=tuple(tip), xytext=tuple(start + 0.9 * (tip - start)),
        arrowprops={"arrowstyle": "-|>", "color": "tab:blue"},
    )  # fmt: skip
    ax.set_aspect("equal", adjustable="datalim")
    ax.margins(0.08)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(
        f"{title}\n{res.distance_m:.2f} m along the heading, {res.speed_cm_s:.1f} cm/s, drift {res.drift_deg:.1f} deg",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
