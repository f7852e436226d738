"""The wizard's progress file: what is done so far, saved as JSON after every answer, so that an
interrupted run resumes where it stopped."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

STATE_VERSION = 1


class State:
    """``data``: ``{"version": 1, "robot": name, "measurements": [...], "steps": {...},
    "faces": {...}}``; a measurement is ``{position, repeat, module, theta_rad, length_m}``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict[str, Any] = self.empty()

    @staticmethod
    def empty() -> dict[str, Any]:
        return {"version": STATE_VERSION, "measurements": [], "steps": {}}

    def load(self) -> bool:
        try:
            d = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError):
            return False
        if not isinstance(d, dict) or d.get("version") != STATE_VERSION:
            return False
        self.data = d
        return True

    def save(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1))
        tmp.replace(self.path)

    @property
    def measurements(self) -> list[dict[str, Any]]:
        return self.data["measurements"]
