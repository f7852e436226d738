"""Which candidate frame H_j a controller works in, tick by tick (Eq. 10 and a steering rule).

``SelectionRule()`` is the paper's Eq. 10 exactly: among J_mu, the frame with the smallest
|reduced track| of the commanded direction, i.e. the frame whose forward axis is nearest the goal.
That is right for a policy that moves the robot along its frame's forward axis (GPS-SyNC learns
to). A constant shape (QuickStep) does not have to: it moves the robot in whatever direction its
shape tips it, and on this simulator the shipped QuickStep shape leaves a Delta face about 25-45
degrees to the right of its frame's forward axis. Two settings steer such a shape
(``docs/symmetry.md``, "Steering a constant shape"):

* ``delta_track_rad``: on a Delta face, pick the frame in which the goal lies nearest this reduced
  direction (the shape's own direction of motion) instead of nearest 0. It has no effect on a
  Lambda face: the two Lambda frames are mirror images across the frame's lateral axis, so the
  rule "nearest theta" splits them at +-90 degrees whatever theta is.
* ``hysteresis_rad``: keep the frame of the previous tick while the bottom face is unchanged and
  the kept frame is within this margin of the best one, so the shape is not swapped for another
  (a long trip for every motor) each time the goal direction wobbles across a boundary.

Both default to 0 (Eq. 10). The rule is part of a QuickStep JSON and of a bundle's manifest.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.robot.remap import Remap
from onboard.robot.topology import DELTA, FloatArray

MAX_DELTA_TRACK_DEG = 60.0  # beyond +-60 degrees another Delta frame is the same rule
MAX_HYSTERESIS_DEG = 120.0


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class SelectionRule:
    delta_track_rad: float = 0.0
    hysteresis_rad: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delta_track_rad) and math.isfinite(self.hysteresis_rad)):
            raise ValueError("selection rule angles must be finite")
        if abs(math.degrees(self.delta_track_rad)) > MAX_DELTA_TRACK_DEG + 1e-9:
            raise ValueError(
                f"delta_track_deg {math.degrees(self.delta_track_rad):.1f} is outside "
                f"+-{MAX_DELTA_TRACK_DEG:.0f}"
            )
        if not 0.0 <= math.degrees(self.hysteresis_rad) <= MAX_HYSTERESIS_DEG + 1e-9:
            raise ValueError(
                f"hysteresis_deg {math.degrees(self.hysteresis_rad):.1f} is outside "
                f"[0, {MAX_HYSTERESIS_DEG:.0f}]"
            )

    @property
    def is_eq10(self) -> bool:
        return self.delta_track_rad == 0.0 and self.hysteresis_rad == 0.0

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> SelectionRule:
        """From ``{"delta_track_deg": .., "hysteresis_deg": ..}`` (both optional; None: Eq. 10).

        Raises:
            ValueError: unknown keys, values that are not numbers, or out of range.
        """
        if d is None:
            return cls()
        if not isinstance(d, Mapping):
            raise ValueError(f"selection must be a table/object, got {type(d).__name__}")
        unknown = set(d) - {"delta_track_deg", "hysteresis_deg"}
        if unknown:
            raise ValueError(f"selection has unknown keys {sorted(unknown)}")
        vals = {}
        for k in ("delta_track_deg", "hysteresis_deg"):
            v = d.get(k, 0.0)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"selection {k} must be a number, got {v!r}")
            vals[k] = math.radians(float(v))
        return cls(vals["delta_track_deg"], vals["hysteresis_deg"])

    def as_dict(self) -> dict[str, float]:
        return {
            "delta_track_deg": round(math.degrees(self.delta_track_rad), 6),
            "hysteresis_deg": round(math.degrees(self.hysteresis_rad), 6),
        }


class Selector:
    """Applies a ``SelectionRule`` tick by tick (it remembers the last frame for hysteresis)."""

    def __init__(self, rule: SelectionRule | None = None) -> None:
        self.rule = rule or SelectionRule()
        self._last: tuple[int, int] | None = None  # (face, j)

    def reset(self) -> None:
        self._last = None

    def _error(self, o: Remap, direction: FloatArray) -> float:
        theta = self.rule.delta_track_rad if o.face_type == DELTA else 0.0
        return abs(_wrap(o.track(direction) - theta))

    def choose(self, opts: tuple[Remap, ...], direction: FloatArray) -> Remap:
        """The frame for this tick among the candidates ``opts`` (one face's J_mu)."""
        errs = [self._error(o, direction) for o in opts]
        k = int(np.argmin(errs))  # first on ties, as Eq. 10's select_among
        h = opts[k]
        if self.rule.hysteresis_rad > 0.0 and self._last is not None and self._last[0] == h.face:
            for o, e in zip(opts, errs, strict=True):
                if o.j == self._last[1] and e < errs[k] + self.rule.hysteresis_rad:
                    h = o
                    break
        self._last = (h.face, h.j)
        return h
