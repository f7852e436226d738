"""Issue 45, finding 5 ("config keys are documented only in comments"): the training config's
reference is generated from the code that reads and checks it, and the committed one is that
output."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from sim.physics.worldspec import WORLD_KEYS
from toolchain.config_reference import reference
from toolchain.gps.config import GpsConfig
from toolchain.gps.cstep import CStepConfig

DOC = Path(__file__).resolve().parents[2] / "docs" / "training-config-reference.md"


def test_the_committed_reference_is_what_the_code_generates():
    assert DOC.read_text() == reference(), (
        "docs/training-config-reference.md is stale: python -m toolchain.config_reference > "
        "docs/training-config-reference.md"
    )


def _row(text: str, section: str, key: str) -> list[str]:
    part = text.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    (row,) = [r for r in part.splitlines() if r.startswith(f"| `{key}` |")]
    return [c.strip() for c in re.split(r"(?<!\\)\|", row.strip("|"))]  # not an escaped \|


def test_every_key_a_config_may_hold_is_there_with_its_default_and_rule():
    text = reference()
    for k in WORLD_KEYS:
        assert _row(text, "The world", k)[0] == f"`{k}`"
    for k in ("iterations", "workers"):
        assert _row(text, "The run", k)
    for f in dataclasses.fields(GpsConfig):
        if f.name != "cstep":
            cells = _row(text, "The algorithm", f.name)
            assert len(cells) == 5 and cells[2].startswith("`"), cells
    for f in dataclasses.fields(CStepConfig):
        assert _row(text, "[cstep]", f.name)
    # rules come from the checks and the constrained types
    assert "must be 'lqg' or 'sim'" in _row(text, "[cstep]", "method")[3]
    assert _row(text, "[cstep]", "t_sub")[3] == "an integer >= 1"
    assert "must be in (0, 80)" in _row(text, "The world", "rough_slope_deg")[3]
