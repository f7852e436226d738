"""The Ascent evaluation (paper Sec. 7.3, Fig. 22): on the ``ascent`` terrain every trial is the
uphill task (``sim.physics.waypoints.uphill_path``: 6 waypoints up the slope), scored by how many of its
waypoints the robot hit. ``summary`` gives the occurrence of each final count and the shares that
reached the top and the halfway point, in the two readings below; ``plot_histograms`` draws
Fig. 22 from evaluations' ``results.json`` (one panel per slope, one bar series per controller and
system); ``python -m toolchain.ascent DIR ... [--out fig22.png] [--name NAME ...]`` prints both
readings of each evaluation (from its per-trial waypoint lists, so older ``results.json`` get both)
and draws Fig. 22 from several.

Two readings of "reaches the top" (the paper, Sec. 7.3, gives "the final waypoint count" and the
shares that "successfully ascend" and reach "the halfway point", not how a waypoint missed on the
way counts):

- **all hit** (``top_share``, ``halfway_share``, ``counts``): the trial hit all six waypoints
  (halfway: at least three). A trial that times out on waypoint 4 beside it and then hits 5 and 6
  has 5 and did not reach the top in this reading.
- **top waypoint hit** (``top_reached_share``, ``halfway_reached_share``, ``highest_counts``): the
  highest waypoint the trial hit, counted from 1; it reached the top when it hit the sixth, the
  one at the top, whatever it missed on the way (halfway: it hit the third or a higher one).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from onboard import plotting


def summary(hit_lists: list[list[int]], waypoints: int) -> dict[str, Any]:
    """Both readings (module docstring) from each trial's hit waypoint indices (0-based):
    ``counts[k]``, trials that ended with k waypoints hit, and ``highest_counts[k]``, trials whose
    highest hit waypoint is the k-th (0: none), k = 0..``waypoints``."""
    hits = [len(h) for h in hit_lists]
    highest = [max(h) + 1 if h else 0 for h in hit_lists]
    counts = np.bincount(np.clip(hits, 0, waypoints), minlength=waypoints + 1)
    reached = np.bincount(np.clip(highest, 0, waypoints), minlength=waypoints + 1)
    n = max(len(hits), 1)
    half = (waypoints + 1) // 2
    return {
        "waypoints": waypoints,
        "counts": [int(c) for c in counts],
        "top_share": float(counts[waypoints] / n),
        "halfway_share": float(counts[half:].sum() / n),
        "highest_counts": [int(c) for c in reached],
        "top_reached_share": float(reached[waypoints] / n),
        "halfway_reached_share": float(reached[half:].sum() / n),
    }


def summary_of(doc: dict[str, Any]) -> dict[str, Any]:
    """``summary`` of an Ascent evaluation's ``results.json`` from its per-trial waypoint lists."""
    return summary([t["waypoints_hit"] for t in doc["per_trial"]], doc["ascent"]["waypoints"])


def line(a: dict[str, Any]) -> str:
    """One line with both readings of a ``summary``."""
    return (
        f"all hit: {a['counts']} (0..{a['waypoints']}), top {100 * a['top_share']:.0f} %, "
        f"halfway {100 * a['halfway_share']:.0f} %; top waypoint hit: highest "
        f"{a['highest_counts']}, top {100 * a['top_reached_share']:.0f} %, "
        f"halfway {100 * a['halfway_reached_share']:.0f} %"
    )


def plot_histograms(docs: list[dict[str, Any]], out: Path) -> None:
    """Fig. 22: for each slope, the occurrence rate of each final waypoint count, one series per
    evaluation (its controller name and system)."""
    plt = plotting.pyplot()
    slopes = sorted({float(d["slope_deg"]) for d in docs})
    most = max(sum(float(d["slope_deg"]) == slope for d in docs) for slope in slopes)
    fig, axes = plt.subplots(  # the legend below each panel, clear of the bars
        1, len(slopes), figsize=(5.0 * len(slopes), 3.6 + 0.18 * most), squeeze=False
    )
    for ax, slope in zip(axes[0], slopes, strict=True):
        here = [d for d in docs if float(d["slope_deg"]) == slope]
        width = 0.8 / max(len(here), 1)
        for i, d in enumerate(here):
            a = summary_of(d)
            k = np.arange(a["waypoints"] + 1)
            rate = np.asarray(a["counts"]) / max(d["trials"], 1)
            label = (
                f"{d['controller']} ({d['system']}): top {100 * a['top_share']:.0f} % "
                f"(top waypoint hit {100 * a['top_reached_share']:.0f} %)"
            )
            ax.bar(k - 0.4 + width * (i + 0.5), rate, width, label=label)
        ax.set_title(f"Ascent, {slope:g} degree incline, {here[0]['trials']} trials")
        ax.set_xlabel("waypoints hit (of 6)")
        ax.set_ylabel("occurrence rate")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2))
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from onboard import cli

    p = cli.ArgumentParser(
        prog="python -m toolchain.ascent",
        description="Print both readings of the top and halfway shares of Ascent evaluations "
        "(all six waypoints hit; the top waypoint hit: `python -m pydoc toolchain.ascent`) and "
        "draw Fig. 22 (one panel per slope) from their results.json.",
    )
    p.add_argument("dirs", nargs="+", type=Path, help="toolchain eval --terrain ascent outputs")
    p.add_argument("--out", type=Path, help="the .png to write (default: print only)")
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
        if "ascent" not in doc or "per_trial" not in doc:
            p.error(
                f"{d} holds no Ascent evaluation (a results.json with 'ascent' and 'per_trial')"
            )
        docs.append(doc)
    for doc, name in zip(docs, a.name, strict=False):
        doc["controller"] = name
    for d, doc in zip(a.dirs, docs, strict=True):
        print(f"{d}: {doc['trials']} trials at {doc['slope_deg']:g} deg; {line(summary_of(doc))}")
    if a.out is None:
        return 0
    a.out.parent.mkdir(parents=True, exist_ok=True)
    plot_histograms(docs, a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
