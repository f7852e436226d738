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


def save_compact(fig: Any, path: Any, dpi: int = 72, colors: int = 64) -> None:
    """Save ``fig`` as a palette PNG of at most ``colors`` colours: a line plot loses nothing a
    reader sees and takes a fraction of the space (the store's budget, docs/results.md)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    buf.seek(0)
    with Image.open(buf) as im:
        im.convert("RGB").quantize(colors=colors).save(path, format="PNG", optimize=True)
