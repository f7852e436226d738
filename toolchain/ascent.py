"""The Ascent evaluation (paper Sec. 7.3, Fig. 22): on the ``ascent`` terrain every trial is the
uphill task (``sim.waypoints.uphill_path``: 6 waypoints up the slope), scored by how many of its
waypoints the robot hit. ``summary`` gives the occurrence of each final count and the shares that
reached the top and the halfway point; ``plot_histograms`` draws Fig. 22 from evaluations'
``results.json`` (one panel per slope, one bar series per controller and system);
``python -m toolchain.ascent DIR ... --out fig22.png [--name NAME ...]`` draws it from several
evaluations."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from onboard import plotting


def summary(hits: list[int], waypoints: int) -> dict[str, Any]:
    """``counts[k]``: trials that ended with k waypoints hit, k = 0..``waypoints``."""
    counts = np.bincount(np.clip(hits, 0, waypoints), minlength=waypoints + 1)
    n = max(len(hits), 1)
    return {
        "waypoints": waypoints,
        "counts": [int(c) for c in counts],
        "top_share": float(counts[waypoints] / n),
        "halfway_share": float(counts[(waypoints + 1) // 2 :].sum() / n),
    }


def plot_histograms(docs: list[dict[str, Any]], out: Path) -> None:
    """Fig. 22: for each slope, the occurrence rate of each final waypoint count, one series per
    evaluation (its controller name and system)."""
    plt = plotting.pyplot()
    slopes = sorted({float(d["slope_deg"]) for d in docs})
    fig, axes = plt.subplots(1, len(slopes), figsize=(5.0 * len(slopes), 3.6), squeeze=False)
    for ax, slope in zip(axes[0], slopes, strict=True):
        here = [d for d in docs if float(d["slope_deg"]) == slope]
        width = 0.8 / max(len(here), 1)
        for i, d in enumerate(here):
            a = d["ascent"]
            k = np.arange(a["waypoints"] + 1)
            rate = np.asarray(a["counts"]) / max(d["trials"], 1)
            label = f"{d['controller']} ({d['system']}): top {100 * a['top_share']:.0f} %"
            ax.bar(k - 0.4 + width * (i + 0.5), rate, width, label=label)
        ax.set_title(f"Ascent, {slope:g} degree incline, {here[0]['trials']} trials")
        ax.set_xlabel("waypoints reached (of 6)")
        ax.set_ylabel("occurrence rate")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from onboard import cli

    p = cli.ArgumentParser(
        prog="python -m toolchain.ascent",
        description="Draw Fig. 22 (one panel per slope) from Ascent evaluations' results.json.",
    )
    p.add_argument("dirs", nargs="+", type=Path, help="toolchain eval --terrain ascent outputs")
    p.add_argument("--out", type=Path, required=True, help="the .png to write")
    p.add_argument(
        "--name",
        action="append",
        default=[],
        help="the legend's controller name of each directory, in order (once per directory; "
        "default: the name each evaluation recorded)",
    )
    a = p.parse_args(argv)
    if a.name and len(a.name) != len(a.dirs):
        p.error(f"--name given {len(a.name)} times for {len(a.dirs)} directories")
    docs = []
    for d in a.dirs:
        f = d / "results.json"
        doc = json.loads(f.read_text()) if f.is_file() else {}
        if "ascent" not in doc:
            p.error(f"{d} holds no Ascent evaluation (a results.json with 'ascent')")
        docs.append(doc)
    for doc, name in zip(docs, a.name, strict=False):
        doc["controller"] = name
    a.out.parent.mkdir(parents=True, exist_ok=True)
    plot_histograms(docs, a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
