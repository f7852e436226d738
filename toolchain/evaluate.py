"""The paper's evaluation (Sec. 6.1, 7): waypoint hits and misses, forward and lateral speed,
Lambda->Lambda share of face transitions; a constant-heading task as in the hardware trials.

Forward speed: the CoM's ground-plane velocity along the direction to the active waypoint;
lateral: the component across it (signed, so its mean is ~0 and its spread shows weaving).
Both in cm/s, averaged over the trial's control steps.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from onboard.robot.topology import LAMBDA, topology
from sim.episode import Episode
from sim.errors import SimulationDiverged
from toolchain.controllers import ReducedController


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

    @property
    def lambda_lambda_share(self) -> float:
        return self.lambda_lambda / self.transitions if self.transitions else 0.0

    def as_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["lambda_lambda_share"] = self.lambda_lambda_share
        return d


def run_trial(
    ep: Episode,
    ctrl: ReducedController,
    seed: int,
    duration_s: float,
    constant_heading: bool = False,
    heading_rad: float = 0.0,
) -> TrialResult:
    """One trial: reset with ``seed``, run ``ctrl`` for ``duration_s``, score it."""
    topo = topology()
    step = ep.reset(
        seed,
        heading_rad=heading_rad if constant_heading else None,
        constant_heading=constant_heading,
    )
    start = step.truth.com_m[:2].copy()
    fwd, lat = [], []
    faces = [step.truth.bottom_face]
    track = [start.tolist()]
    n = round(duration_s / ep.cfg.control_dt_s)
    diverged = False
    for _ in range(n):
        g = ep.goal_direction()
        if constant_heading:
            g = np.array([np.cos(heading_rad), np.sin(heading_rad)])
        try:
            step = ep.step(ctrl.decide(step, g).target_rest_m)
        except SimulationDiverged:
            diverged = True
            break
        v = step.truth.com_vel_m_s[:2]
        fwd.append(float(v @ g))
        lat.append(float(v[0] * -g[1] + v[1] * g[0]))
        if step.truth.bottom_face != faces[-1]:
            faces.append(step.truth.bottom_face)
        track.append(step.truth.com_m[:2].tolist())
    kinds = topo.face_type[np.array(faces)]
    ll = int(np.sum((kinds[1:] == LAMBDA) & (kinds[:-1] == LAMBDA)))
    end = np.array(track[-1])
    disp = end - start
    h = np.array([np.cos(heading_rad), np.sin(heading_rad)])
    along = float(disp @ h)
    drift = (
        float(np.degrees(np.arctan2(disp[0] * -h[1] + disp[1] * h[0], along)))
        if np.hypot(*disp) > 1e-6
        else 0.0
    )
    ev = ep.tracker.events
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
    out["diverged"] = {"mean": float(sum(r.diverged for r in results)), "std": 0.0}
    return out
