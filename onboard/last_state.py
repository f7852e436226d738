"""The spools at the end of the last run, and the start-up check of the calibration against them
(``docs/safety.md``, "A calibration that is valid and physically wrong").

A calibration file can pass every range check and still be wrong about the real cable (a
``length_at_zero_m`` edited 10 cm off): the bounds are then enforced on what the service
believes, not on the cable. The robot's own sensors cannot tell at rest: a 10 cm error on one
cable tilts the bars of the resting robot by about 1 degree, less than the shape model's own
error (measured: ``results/safety/README.md``). What the service can check is that the cables
did not change under it: it keeps, in ``<telemetry.dir>/last-state.json``, each spool's encoder
angle and the rest length its calibration gave, written while it runs (at most once a second,
atomically, by the telemetry writer). At the next start, for every spool whose encoder reads the
angle it read then (it did not turn), the calibration now loaded must give the same rest length
within ``TOLERANCE_M``. A spool where it does not is a ``calibration_changed`` fault: the robot
holds until the operator accepts the new calibration (SIGUSR2), with one line naming the spools
and by how much. A spool that turned since is not checked (nothing is known of it), and a first
start (no file) checks nothing.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FILE = "last-state.json"
FORMAT = 1
ENCODER_SAME_RAD = 0.05  # an encoder within this of its last reading: the spool did not turn
TOLERANCE_M = 0.02  # a calibration that moves a resting cable by more has changed


@dataclass(frozen=True, eq=False)
class LastState:
    encoder_rad: np.ndarray  # [24]
    rest_length_m: np.ndarray  # [24] through the calibration of that run
    calibration: str  # where that calibration came from

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "encoder_rad": [round(float(x), 5) for x in self.encoder_rad],
            "rest_length_m": [round(float(x), 5) for x in self.rest_length_m],
            "calibration": self.calibration,
        }


def read_last_state(directory: str | Path) -> LastState | None:
    """The last run's state, or None (no file, or one that is not a whole, valid record: a
    torn or corrupt file checks nothing rather than stopping the robot on a guess)."""
    try:
        doc = json.loads((Path(directory) / FILE).read_text())
        enc = np.array(doc["encoder_rad"], dtype=np.float64)
        rest = np.array(doc["rest_length_m"], dtype=np.float64)
        ok = doc.get("format") == FORMAT and enc.shape == rest.shape == (24,)
        if not ok or not (np.isfinite(enc).all() and np.isfinite(rest).all()):
            return None
        return LastState(enc, rest, str(doc.get("calibration", "")))
    except (OSError, ValueError, TypeError, KeyError):
        return None


def changed_spools(
    last: LastState, encoder_rad: np.ndarray, rest_now_m: np.ndarray
) -> dict[int, float]:
    """Spools that did not turn whose rest length now differs from the last run's by more than
    ``TOLERANCE_M``: {module: difference m}."""
    still = np.abs(np.asarray(encoder_rad) - last.encoder_rad) <= ENCODER_SAME_RAD
    diff = np.asarray(rest_now_m) - last.rest_length_m
    bad = still & (np.abs(diff) > TOLERANCE_M)
    return {int(m): float(diff[m]) for m in np.flatnonzero(bad) if math.isfinite(diff[m])}


def describe(changed: dict[int, float], calibration: str) -> str:
    spools = ", ".join(f"spool {m} by {100 * d:+.1f} cm" for m, d in sorted(changed.items()))
    return (
        f"the calibration ({calibration}) moves cables that did not turn since the last run: "
        f"{spools}; check it, then accept it with the operator's release (SIGUSR2)"
    )
