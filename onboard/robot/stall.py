"""Stall recovery: turn the commanded direction for a moment when the robot stops tipping.

A learned policy is a deterministic map from observation to shape. Where its shape holds the
robot still on a face (a static equilibrium, on a slope most often), the next tick sees the
same observation and answers the same shape, so the robot stays put until the higher layer
changes the goal: on the waypoint task until the waypoint times out (paper Sec. 6.1). During
training the exploration noise knocks it out of such states, so the policy seldom learns to
leave them.

``StallRule(after_s, kick_s, angle_deg)``: when the bottom face has not changed for
``after_s`` seconds, the direction given to the policy (and to the frame selection) is turned
by ``angle_deg`` about the vertical for ``kick_s`` seconds. A face change does not end a kick;
it restarts the count to the next one, which also restarts when a kick begins. The first kick
turns clockwise seen from above (a negative angle), and each later one the other way.
This is a layer above the policy, between the waypoint system and the controller (the "higher
layer of autonomy" of paper Sec. 3.2), and it is **not part of the paper's GPS-SyNC**: it is off
unless a bundle's manifest or ``toolchain eval --stall-kick`` asks for it
(``docs/onboard.md``, "Stall recovery"; measured in ``results/README.md``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.robot.topology import FloatArray

MAX_AFTER_S = 60.0
MAX_KICK_S = 10.0
MAX_ANGLE_DEG = 180.0
KEYS = ("after_s", "kick_s", "angle_deg")


@dataclass(frozen=True)
class StallRule:
    after_s: float
    kick_s: float
    angle_deg: float

    def __post_init__(self) -> None:
        vals = (self.after_s, self.kick_s, self.angle_deg)
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in vals):
            raise ValueError(f"stall rule values must be finite numbers, got {vals}")
        if not 0.0 < self.after_s <= MAX_AFTER_S:
            raise ValueError(f"stall after_s {self.after_s} is outside (0, {MAX_AFTER_S:.0f}]")
        if not 0.0 < self.kick_s <= MAX_KICK_S:
            raise ValueError(f"stall kick_s {self.kick_s} is outside (0, {MAX_KICK_S:.0f}]")
        if not 0.0 < self.angle_deg <= MAX_ANGLE_DEG:
            raise ValueError(
                f"stall angle_deg {self.angle_deg} is outside (0, {MAX_ANGLE_DEG:.0f}]"
            )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> StallRule | None:
        """From ``{"after_s": .., "kick_s": .., "angle_deg": ..}`` (all three); None: no rule.

        Raises:
            ValueError: not a table, unknown or missing keys, values that are not numbers, or
                out of range.
        """
        if d is None:
            return None
        if not isinstance(d, Mapping):
            raise ValueError(f"stall must be a table/object, got {type(d).__name__}")
        if set(d) != set(KEYS):
            raise ValueError(f"stall needs exactly the keys {list(KEYS)}, got {sorted(d)}")
        for k in KEYS:
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"stall {k} must be a number, got {v!r}")
        return cls(float(d["after_s"]), float(d["kick_s"]), float(d["angle_deg"]))

    @classmethod
    def parse(cls, text: str) -> StallRule:
        """From ``"AFTER,KICK,ANGLE"`` (the command-line form), e.g. ``"3,1.5,45"``."""
        parts = text.split(",")
        if len(parts) != 3:
            raise ValueError(f"stall kick is AFTER_S,KICK_S,ANGLE_DEG, got {text!r}")
        try:
            a, k, g = (float(p) for p in parts)
        except ValueError:
            raise ValueError(f"stall kick values must be numbers, got {text!r}") from None
        return cls(a, k, g)

    def as_dict(self) -> dict[str, float]:
        return {"after_s": self.after_s, "kick_s": self.kick_s, "angle_deg": self.angle_deg}


class StallKick:
    """Applies a ``StallRule`` tick by tick; ``tick_s`` is the control period (10 Hz)."""

    def __init__(self, rule: StallRule, tick_s: float = 0.1) -> None:
        if not (math.isfinite(tick_s) and tick_s > 0.0):
            raise ValueError(f"tick_s must be positive, got {tick_s}")
        self.rule = rule
        self._after = max(1, round(rule.after_s / tick_s))
        self._kick = max(1, round(rule.kick_s / tick_s))
        self.kicks = 0  # kicks started since the last reset
        self.reset()

    def reset(self) -> None:
        self._face: int | None = None
        self._still = 0  # ticks on the same face (not counting the first)
        self._left = 0  # ticks of the current kick still to run
        self._sign = 1.0
        self.kicks = 0

    @property
    def kicking(self) -> bool:
        return self._left > 0

    def direction(self, face: int, goal: FloatArray) -> FloatArray:
        """The direction to give the policy this tick: ``goal`` (``[2]``, horizontal), turned
        while a kick runs."""
        if face != self._face:
            self._face, self._still = face, 0
        else:
            self._still += 1
        if self._left == 0 and self._still >= self._after:
            self._left, self._still = self._kick, 0
            self._sign = -self._sign
            self.kicks += 1
        if self._left == 0:
            return goal
        self._left -= 1
        a = math.radians(self._sign * self.rule.angle_deg)
        c, s = math.cos(a), math.sin(a)
        g = np.asarray(goal, dtype=np.float64)
        return np.array([c * g[0] - s * g[1], s * g[0] + c * g[1]])
