"""Waypoint paths and the hit/miss bookkeeping of the paper's Sec. 6.1.

Meandering paths start at the robot's CoM, with b/2 between neighbouring waypoints; the heading of
each leg turns by a random amount (Gaussian, 25 degrees by default) pulled back toward the path's
initial heading so the path meanders instead of curling up. On a mesh terrain the path stays
``edge_margin_b`` bar lengths inside the mesh's edge: a leg that would cross that line is
mirrored off it (the heading and the heading it is pulled back toward, both), so the path turns
back instead of leading the robot off the mesh (the Rough mesh is 40 m square, and half of the
paths from its centre would leave it within 26 waypoints; a path that never reaches the line is
unchanged, draw for draw). A waypoint is hit when the CoM comes
within b/4 (ground-plane distance); it is missed when ``timeout_s`` (10 s) passes since the last
hit or miss (or the start); either way the next one becomes active.

The Ascent task (Sec. 7.3: "a sequence of 6 waypoints that advance directly up the slope, with
random offsets in the lateral direction"; the paper gives no spacing or timeout for it): our
reading puts the first waypoint at the foot of the slope (x = 0, the robot starts 2.5 m before
it) and the others b/2 apart up the slope (+x, the waypoint system's spacing), each offset
across the slope by a uniform draw within the hit radius, with a 20 s timeout (the climb is
slower than the flat). The trial's score is the number of waypoints hit (Fig. 22).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def along_and_drift(disp: np.ndarray, heading_rad: float) -> tuple[float, float]:
    """The constant-heading task's score (Sec. 8.2): the displacement ``disp`` ``[2]`` along the
    heading, m, and its angle from it (the drift), degrees (evaluation and ``sim.hil``)."""
    h = np.array([np.cos(heading_rad), np.sin(heading_rad)])
    along = float(disp @ h)
    if np.hypot(*disp) <= 1e-6:
        return along, 0.0
    return along, float(np.degrees(np.arctan2(disp[0] * -h[1] + disp[1] * h[0], along)))


@dataclass(frozen=True)
class WaypointConfig:
    spacing_b: float = 0.5
    hit_radius_b: float = 0.25
    timeout_s: float = 10.0
    turn_sigma_deg: float = 25.0
    pull_back: float = 0.1  # fraction of the heading error to the initial heading removed per leg
    count: int = 400
    uphill_count: int = 6  # the Ascent task's waypoints
    uphill_timeout_s: float = 20.0
    edge_margin_b: float = 1.5  # meandering paths keep this far inside a mesh terrain's edge

    def __post_init__(self) -> None:
        if self.spacing_b <= 0 or self.hit_radius_b <= 0 or self.timeout_s <= 0 or self.count < 1:
            raise ValueError("waypoint spacing, hit radius, timeout and count must be positive")
        if self.uphill_count < 1 or self.uphill_timeout_s <= 0:
            raise ValueError("the ascent task's waypoint count and timeout must be positive")
        if self.edge_margin_b < 0:
            raise ValueError("the waypoints' edge margin must be >= 0")


def meandering_path(
    start_xy: np.ndarray,
    b: float,
    rng: np.random.Generator,
    cfg: WaypointConfig = WaypointConfig(),
    heading_rad: float | None = None,
    bounds: tuple[float, float, float, float] | None = None,
) -> np.ndarray:
    """``[count, 2]`` waypoints; the first is ``spacing`` away from ``start_xy``.

    ``bounds`` (xmin, xmax, ymin, ymax): a leg that would end outside it, heading out, is
    mirrored off the side it would cross (module docstring); a path that starts outside heads in
    and then stays. None: unbounded.
    """
    h0 = rng.uniform(-np.pi, np.pi) if heading_rad is None else heading_rad
    h = h0
    pts = np.empty((cfg.count, 2))
    p = np.asarray(start_xy, dtype=np.float64)[:2].copy()
    step = cfg.spacing_b * b
    for k in range(cfg.count):
        h += np.radians(cfg.turn_sigma_deg) * rng.normal() - cfg.pull_back * (h - h0)
        d = np.array([np.cos(h), np.sin(h)])
        if bounds is not None:  # mirror a component that leads out across a side
            q = p + step * d
            xmin, xmax, ymin, ymax = bounds
            if (q[0] < xmin and d[0] < 0) or (q[0] > xmax and d[0] > 0):
                h, h0 = np.pi - h, np.pi - h0  # x component mirrored
            if (q[1] < ymin and d[1] < 0) or (q[1] > ymax and d[1] > 0):
                h, h0 = -h, -h0  # y component mirrored
            d = np.array([np.cos(h), np.sin(h)])
        p = p + step * d
        pts[k] = p
    return pts


def straight_path(
    start_xy: np.ndarray, heading_rad: float, b: float, cfg: WaypointConfig = WaypointConfig()
) -> np.ndarray:
    """Waypoints along a constant heading (the hardware-style constant-heading task)."""
    d = np.array([np.cos(heading_rad), np.sin(heading_rad)])
    k = np.arange(1, cfg.count + 1)[:, None]
    return np.asarray(start_xy, dtype=np.float64)[:2] + k * cfg.spacing_b * b * d


def uphill_path(
    start_xy: np.ndarray, b: float, rng: np.random.Generator, cfg: WaypointConfig = WaypointConfig()
) -> np.ndarray:
    """The Ascent task's ``[uphill_count, 2]`` waypoints: up the slope (+x) from its foot at
    x = 0, b/2 apart, each within the hit radius of the start's y (module docstring)."""
    k = np.arange(cfg.uphill_count)
    y = float(np.asarray(start_xy)[1]) + cfg.hit_radius_b * b * rng.uniform(-1, 1, len(k))
    return np.stack([k * cfg.spacing_b * b, y], axis=1)


@dataclass
class WaypointTracker:
    """Which waypoint is active, and the hits and misses so far."""

    points: np.ndarray
    b: float
    cfg: WaypointConfig = field(default_factory=WaypointConfig)
    timeout_s: float | None = None  # None: cfg.timeout_s
    active: int = 0
    hits: int = 0
    misses: int = 0
    last_event_s: float = 0.0
    events: list[tuple[float, int, str]] = field(default_factory=list)

    def goal_direction(self, com_xy: np.ndarray) -> np.ndarray:
        """Unit ground-plane direction from the CoM to the active waypoint, ``[2]``."""
        g = self.points[min(self.active, len(self.points) - 1)] - np.asarray(com_xy)[:2]
        n = float(np.hypot(*g))
        return g / n if n > 1e-12 else np.array([1.0, 0.0])

    @property
    def finished(self) -> bool:
        """Every waypoint hit or missed."""
        return self.active >= len(self.points)

    def update(self, com_xy: np.ndarray, t_s: float) -> str | None:
        """Register a hit or a miss at time ``t_s``; returns "hit", "miss" or None."""
        if self.active >= len(self.points):
            return None
        d = float(np.hypot(*(self.points[self.active] - np.asarray(com_xy)[:2])))
        event = None
        if d < self.cfg.hit_radius_b * self.b:
            self.hits += 1
            event = "hit"
        elif t_s - self.last_event_s >= (self.timeout_s or self.cfg.timeout_s):
            self.misses += 1
            event = "miss"
        if event is not None:
            self.events.append((t_s, self.active, event))
            self.active += 1
            self.last_event_s = t_s
        return event
