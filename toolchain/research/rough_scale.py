"""How big the Rough field's hills are at the robot's scale, next to coarser fields with the same
per-facet slope statistic (results/log.md, "Rough and Ascent").

The paper (Sec. 6.2) pins its Rough down by two statements: the per-facet maximal slope is
44 ± 16 degrees, and "hills and troughs exist on length scales similar to the size of SBv2, with
frequent height changes on the order of b/2 and as high as b in extreme cases". The facet
statistic depends on the grid the heights are sampled on, so it alone does not fix the hills.
This prints, for the shipped field (``sim.physics.terrain.rough``: 0.25 m grid, 0.4 m correlation plus
30 % of a 0.25 m component) and for fields on coarser grids, each scaled so its facets have the
same 44 degrees mean: the facet slopes, and the height difference between points one bar
length b apart (median, 90th and 99th percentile, in units of b) along a grid axis.

    python -m toolchain.research.rough_scale            # under a second; numpy only, no physics
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from onboard.constants import BAR_LENGTH_M
from sim.physics.terrain import (
    ROUGH_CORRELATION_M,
    ROUGH_FINE_SHARE,
    ROUGH_SPACING_M,
    facet_slopes_deg,
    rough,
)

# (grid spacing m, correlation length m, share of a 0.25 m component): coarser alternatives
ALTERNATIVES = ((0.4, 0.6, 0.0), (0.5, 0.8, 0.0), (0.5, 1.0, 0.0), (1.0, 1.2, 0.0))


def scale_stats(h: np.ndarray, spacing_m: float, b: float = BAR_LENGTH_M) -> dict[str, float]:
    """Facet slopes (degrees) and height differences one bar length apart (units of b)."""
    fs = facet_slopes_deg(h, spacing_m)
    lag = max(1, int(round(b / spacing_m)))
    d = np.abs(h[lag:, :] - h[:-lag, :]).ravel() / b
    return {
        "facet_mean_deg": float(fs.mean()),
        "facet_std_deg": float(fs.std()),
        "dh_median_b": float(np.median(d)),
        "dh_p90_b": float(np.percentile(d, 90)),
        "dh_p99_b": float(np.percentile(d, 99)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=0, help="terrain seed (default 0, the evaluations')")
    a = p.parse_args(argv)
    fields = [("shipped", ROUGH_SPACING_M, ROUGH_CORRELATION_M, ROUGH_FINE_SHARE)]
    fields += [("coarser", s, c, f) for s, c, f in ALTERNATIVES]
    rows = []
    for name, s, c, f in fields:
        h = rough(a.seed, spacing_m=s, correlation_m=c, fine_share=f).heights_m
        assert h is not None
        rows.append((name, s, c, f, h))
    print(f"b = {BAR_LENGTH_M} m; paper: facets 44 ± 16 deg, height changes ~b/2, up to ~b")
    print("| field | grid (m) | correlation (m) | 0.25 m share | facets (deg) | "
          "dh at b: median | 90th pct | 99th pct |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for name, s, c, f, h in rows:
        st = scale_stats(h, s)
        print(f"| {name} | {s:g} | {c:g} | {f:g} | {st['facet_mean_deg']:.0f} ± "
              f"{st['facet_std_deg']:.0f} | {st['dh_median_b']:.2f} b | {st['dh_p90_b']:.2f} b | "
              f"{st['dh_p99_b']:.2f} b |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
