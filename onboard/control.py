"""The 10 Hz policy step: classifier -> debouncer -> heading -> (stall kick) -> selection ->
observation -> ONNX policy -> H^-1 -> bounds. Pure computation on fused sensor data; never
raises (a failure comes back as a fault string and no targets)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from onboard.bundle import Bundle
from onboard.robot.layout import action_to_rest_lengths, build_observation
from onboard.robot.remap import Remap, candidates
from onboard.robot.selection import Selector
from onboard.robot.stall import StallKick
from onboard.sensing import Fused
from onboard.tracking import Debouncer, HeadingTracker, bar_rotations, estimated_nodes


@dataclass(frozen=True, eq=False)
class ControlResult:
    raw_face: int
    face: int | None  # debounced
    remap: Remap | None
    observation: np.ndarray | None
    targets_m: np.ndarray | None  # [24] physical order, within bounds
    fault: str | None


class PolicyStep:
    def __init__(
        self, bundle: Bundle, heading_rad: float, debounce: int, rest_bounds_m: tuple[float, float]
    ) -> None:
        self.bundle = bundle
        self.b = bundle.bar_length_m
        self.heading_rad = heading_rad
        self.debouncer = Debouncer(debounce)
        self.tracker: HeadingTracker | None = None
        self.bounds = rest_bounds_m
        self._bounds_b = (rest_bounds_m[0] / self.b, rest_bounds_m[1] / self.b)
        self._rot: np.ndarray | None = None
        self.stage_s = {"classify": 0.0, "select": 0.0, "observe": 0.0, "policy": 0.0}
        self.stage_n = 0  # steps that ran the whole pipeline
        self._options: dict[int, tuple[Remap, ...]] = {}
        self.selector = Selector(bundle.selection)  # Eq. 10 unless the bundle says otherwise
        # stall recovery above the policy, when the bundle asks for it (not the paper's)
        self.stall = StallKick(bundle.stall) if bundle.stall is not None else None

    def _candidates(self, face: int) -> tuple[Remap, ...]:
        """J_mu for the estimated (neutral) shape on ``face``: a function of the face only."""
        opts = self._options.get(face)
        if opts is None:
            opts = self._options[face] = candidates(estimated_nodes(face, self.b), face)
        return opts

    def reset(self) -> None:
        """After a safe hold: re-acquire the bottom triangle (the heading is kept)."""
        self.debouncer.reset()
        self.selector.reset()
        if self.stall is not None:
            self.stall.reset()
        self._rot = None

    def step(self, fused: Fused, heading_of: Callable[[int], float] | None = None) -> ControlResult:
        """``heading_of``: the desired direction c_y from a higher layer of autonomy (paper
        Sec. 3.2; the waypoint task), measured in the debounced bottom face's frame (0 = its heading h),
        asked anew every tick; without it the commanded heading is dead-reckoned over face
        changes from the configured one (``HeadingTracker``)."""
        t0 = time.perf_counter()
        try:
            raw = int(self.bundle.classify(fused.features))
        except Exception as err:  # onnxruntime errors
            return ControlResult(-1, None, None, None, None, f"classifier failed: {err}")
        if not 0 <= raw < 20:
            return ControlResult(raw, None, None, None, None, f"classifier answered face {raw}")
        t1 = time.perf_counter()
        self.stage_s["classify"] += t1 - t0
        face = self.debouncer.update(raw)
        if face is None:
            return ControlResult(raw, None, None, None, None, None)  # acquiring: hold the shape
        if heading_of is not None:
            self.tracker = HeadingTracker(face, heading_of(face))
        elif self.tracker is None:
            self.tracker = HeadingTracker(face, self.heading_rad)
        self.tracker.on_face(face)
        goal = self.tracker.goal_world()
        if self.stall is not None:
            goal = self.stall.direction(face, goal)
        h = self.selector.choose(self._candidates(face), goal)
        t2 = time.perf_counter()
        self._rot = bar_rotations(face, fused.bar_up_body, self._rot)
        omega = np.einsum("kij,kj->ki", self._rot, fused.bar_omega_body)
        y = build_observation(h, fused.rest_length_m, omega, goal, self.b)
        t3 = time.perf_counter()
        self.stage_s["select"] += t2 - t1
        self.stage_s["observe"] += t3 - t2
        try:
            u = np.asarray(self.bundle.policy(y), dtype=np.float64)
            self.stage_s["policy"] += time.perf_counter() - t3
            self.stage_n += 1
        except Exception as err:
            return ControlResult(raw, face, h, y, None, f"policy failed: {err}")
        if u.shape != (24,) or not np.all(np.isfinite(u)):
            return ControlResult(raw, face, h, y, None, "policy output not finite")
        # the layout's one action map, clipped to the service's bounds (in units of b)
        targets = action_to_rest_lengths(u, h, self.b, self._bounds_b)
        return ControlResult(raw, face, h, y, targets, None)
