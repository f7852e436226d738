"""The one place that picks matplotlib's backend: every picture the programs write (ground
tracks, learning curves, renders, calibration reports) is a file, drawn with Agg, so no display
is needed. matplotlib is imported on first use only (it is not an onboard dependency; the
programs that draw have it through their extras)."""

from __future__ import annotations

from typing import Any


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
