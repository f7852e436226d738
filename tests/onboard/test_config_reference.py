"""Issue 45, finding 5: the configuration reference is generated from the code that checks the
configuration (``onboard.config_reference``), and the committed one is that output."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from onboard.config import ServiceConfig
from onboard.config_reference import reference

DOC = Path(__file__).resolve().parents[2] / "docs" / "config-reference.md"


def test_the_committed_reference_is_what_the_code_generates():
    assert DOC.read_text() == reference(), (
        "docs/config-reference.md is stale: python -m onboard.config_reference > "
        "docs/config-reference.md"
    )


def test_every_key_is_in_the_reference_with_its_default_and_a_meaning():
    text = reference()
    for f in dataclasses.fields(ServiceConfig):
        section = f.default_factory() if f.default_factory is not dataclasses.MISSING else None
        keys = dataclasses.fields(section) if dataclasses.is_dataclass(section) else [f]
        if section is not None:
            assert f"## [{f.name}]" in text
        for k in keys:
            (row,) = [r for r in text.splitlines() if r.startswith(f"| `{k.name}` |")]
            cells = [c.strip() for c in row.strip("|").split("|")]
            assert len(cells) == 5 and cells[2].startswith("`") and cells[4], row
    assert "(0, 0.5] (Fast's actuators move 0.30 m/s" in text  # a range with its reason
