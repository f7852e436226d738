"""Terrains (paper Sec. 6.2): Flat, Rough and Ascent.

Rough and Ascent are height fields on a square grid, triangulated two triangles per cell and loaded
into DART as a mesh (an OBJ file referenced from a URDF string: dartpy cannot build a MeshShape or
a height field directly; docs/platform-facts.md section 2). Flat is a large box.

* Rough: a seeded Gaussian random field (correlation length 0.4 m, plus a finer 0.25 m component
  at 30 %) on a 0.25 m grid, its amplitude solved by bisection so the mean per-facet maximal slope
  is 44 degrees; the standard deviation then comes out near 15 degrees (paper: 44 +- 16). Points
  one bar length apart differ in height by 0.24 b at the median and 0.89 b at the 99th
  percentile (terrain seed 0, ``toolchain/research/rough_scale.py``): smaller hills than the paper's
  "height changes on the order of b/2 and as high as b", because on this fine grid much of the
  facet statistic comes from the small-scale roughness.
* Ascent: flat for x < 0, then an incline of 20, 25 or 30 degrees rising along +x, with roughness
  of 4 cm amplitude at a 0.3 m correlation length (smaller than the robot).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.physics.errors import ConfigError

ROUGH_SPACING_M = 0.25
ROUGH_CORRELATION_M = 0.4
ROUGH_FINE_SHARE = 0.3  # of the finer 0.25 m component
ROUGH_MEAN_SLOPE_DEG = 44.0
ASCENT_MAX_SLOPE_DEG = 60.0  # an Ascent incline is in (0, this)


@dataclass(frozen=True, eq=False)
class Terrain:
    """A terrain: ``kind`` plus, for mesh terrains, a height grid.

    Attributes:
        kind: "flat", "rough" or "ascent".
        heights_m: ``[nx, ny]`` grid heights (None for flat).
        origin_m: (x, y) of grid node [0, 0].
        spacing_m: grid spacing.
        slope_deg: mean incline (ascent only).
    """

    kind: str
    heights_m: np.ndarray | None = None
    origin_m: tuple[float, float] = (0.0, 0.0)
    spacing_m: float = 1.0
    slope_deg: float = 0.0

    def height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Ground height under (x, y), exact on the triangulation; 0 for flat. Clamped at edges."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if self.heights_m is None:
            return np.zeros(np.broadcast(x, y).shape)
        h = self.heights_m
        u = np.clip((x - self.origin_m[0]) / self.spacing_m, 0, h.shape[0] - 1 - 1e-9)
        v = np.clip((y - self.origin_m[1]) / self.spacing_m, 0, h.shape[1] - 1 - 1e-9)
        i, j = np.floor(u).astype(int), np.floor(v).astype(int)
        fu, fv = u - i, v - j
        h00, h10, h11, h01 = h[i, j], h[i + 1, j], h[i + 1, j + 1], h[i, j + 1]
        lower = fu >= fv  # triangle (00, 10, 11) else (00, 11, 01)
        z_lower = h00 + fu * (h10 - h00) + fv * (h11 - h10)
        z_upper = h00 + fv * (h01 - h00) + fu * (h11 - h01)
        return np.where(lower, z_lower, z_upper)

    def facet_slopes_deg(self) -> np.ndarray:
        """Maximal slope of every triangle of the mesh, degrees (empty for flat)."""
        if self.heights_m is None:
            return np.zeros(0)
        return facet_slopes_deg(self.heights_m, self.spacing_m)

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the mesh; a large square for flat."""
        if self.heights_m is None:
            return (-500.0, 500.0, -500.0, 500.0)
        nx, ny = self.heights_m.shape
        x0, y0 = self.origin_m
        return (x0, x0 + (nx - 1) * self.spacing_m, y0, y0 + (ny - 1) * self.spacing_m)


def facet_slopes_deg(h: np.ndarray, s: float) -> np.ndarray:
    """Per-triangle maximal slope of a height grid ``h [nx, ny]`` with spacing ``s``, degrees."""
    g1 = np.hypot(h[1:, :-1] - h[:-1, :-1], h[1:, 1:] - h[1:, :-1]) / s
    g2 = np.hypot(h[1:, 1:] - h[:-1, 1:], h[:-1, 1:] - h[:-1, :-1]) / s
    return np.degrees(np.arctan(np.concatenate([g1.ravel(), g2.ravel()])))


def _gaussian_field(n: int, spacing: float, corr_m: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-variance periodic Gaussian random field with a Gaussian correlation kernel."""
    white = rng.normal(size=(n, n))
    k = np.fft.fftfreq(n, d=spacing)
    kx, ky = np.meshgrid(k, k, indexing="ij")
    filt = np.exp(-0.5 * (2 * np.pi) ** 2 * (kx**2 + ky**2) * corr_m**2)
    f = np.real(np.fft.ifft2(np.fft.fft2(white) * filt))
    return f / f.std()


def flat() -> Terrain:
    return Terrain("flat")


def check_rough_field(spacing_m: float, correlation_m: float, fine_share: float) -> None:
    """``ConfigError`` unless a Rough field's grid (0.1-2 m), correlation length (0.1-5 m, at
    least the grid) and share of the 0.25 m component (0-1) are in range."""
    if not 0.1 <= spacing_m <= 2.0:
        raise ConfigError(f"rough grid spacing must be in [0.1, 2] m, got {spacing_m}")
    if not spacing_m <= correlation_m <= 5.0:
        raise ConfigError(
            f"rough correlation length must be in [grid spacing, 5] m, got {correlation_m}"
        )
    if not 0.0 <= fine_share <= 1.0:
        raise ConfigError(f"rough 0.25 m component share must be in [0, 1], got {fine_share}")


ROUGH_FIELD_KEYS = ("spacing_m", "correlation_m", "fine_share")


def parse_rough_field(text: str) -> tuple[float, float, float]:
    """``"GRID,CORR,FINE"`` (the command-line form, e.g. ``"0.5,0.8,0"``) -> a checked field;
    ``ConfigError`` names what is wrong."""
    try:
        spacing, corr, fine = (float(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(
            f"{text!r} is not three numbers GRID,CORR,FINE (for example 0.5,0.8,0)"
        ) from None
    check_rough_field(spacing, corr, fine)
    return spacing, corr, fine


def rough(
    seed: int = 0,
    size_m: float = 40.0,
    mean_slope_deg: float = ROUGH_MEAN_SLOPE_DEG,
    spacing_m: float = ROUGH_SPACING_M,
    correlation_m: float = ROUGH_CORRELATION_M,
    fine_share: float = ROUGH_FINE_SHARE,
) -> Terrain:
    """The Rough terrain, centred on the origin, seeded. ``mean_slope_deg``: the mean per-facet
    maximal slope its amplitude is solved for (the paper's 44 degrees by default; a gentler
    Rough of the same shape, scaled down in height, for a curriculum or a difficulty sweep).
    ``spacing_m``, ``correlation_m`` and ``fine_share`` (of the 0.25 m component) build another
    field (``toolchain/research/rough_scale.py`` compares coarser ones); the defaults are the shipped one."""
    if size_m < 5:
        raise ConfigError("rough terrain must be at least 5 m across")
    if not 0 < mean_slope_deg < 80:
        raise ConfigError(
            f"rough mean facet slope must be in (0, 80) degrees, got {mean_slope_deg}"
        )
    check_rough_field(spacing_m, correlation_m, fine_share)
    rng = np.random.default_rng(seed)
    n = int(round(size_m / spacing_m)) + 1
    base = _gaussian_field(n, spacing_m, correlation_m, rng)
    if fine_share:
        base = base + fine_share * _gaussian_field(n, spacing_m, 0.25, rng)
    lo, hi = 0.0, 10.0
    for _ in range(60):  # amplitude giving the target mean slope (monotone in amplitude)
        mid = 0.5 * (lo + hi)
        if facet_slopes_deg(base * mid, spacing_m).mean() < mean_slope_deg:
            lo = mid
        else:
            hi = mid
    h = base * 0.5 * (lo + hi)
    h -= h[n // 2, n // 2]  # start area at height 0
    half = (n - 1) * spacing_m / 2
    return Terrain("rough", h, (-half, -half), spacing_m)


def ascent(
    slope_deg: float = 25.0, seed: int = 0, length_m: float = 30.0, width_m: float = 20.0
) -> Terrain:
    """The Ascent terrain: flat for x < 0, then ``slope_deg`` rising along +x, with small roughness."""
    if not 0 < slope_deg < ASCENT_MAX_SLOPE_DEG:
        raise ConfigError(
            f"ascent slope must be in (0, {ASCENT_MAX_SLOPE_DEG:g}) degrees, got {slope_deg}"
        )
    rng = np.random.default_rng(seed)
    s = 0.2
    x0, y0 = -5.0, -width_m / 2
    nx, ny = int(round((length_m + 5.0) / s)) + 1, int(round(width_m / s)) + 1
    n = max(nx, ny)
    noise = 0.04 * _gaussian_field(n, s, 0.3, rng)[:nx, :ny]
    x = x0 + s * np.arange(nx)
    incline = np.where(x > 0, x * np.tan(np.radians(slope_deg)), 0.0)
    h = incline[:, None] + noise
    return Terrain("ascent", h, (x0, y0), s, slope_deg)


TERRAINS = ("flat", "rough", "ascent")


def make(
    kind: str,
    seed: int = 0,
    slope_deg: float = 25.0,
    rough_slope_deg: float = ROUGH_MEAN_SLOPE_DEG,
    rough_field: tuple[float, float, float] | None = None,
) -> Terrain:
    """A terrain by name: "flat", "rough" (mean facet slope ``rough_slope_deg``; ``rough_field``:
    another field's grid spacing, correlation length and 0.25 m share, default the shipped one)
    or "ascent" (incline ``slope_deg``)."""
    kind = kind.lower()
    if kind == "flat":
        return flat()
    if kind == "rough":
        shipped = (ROUGH_SPACING_M, ROUGH_CORRELATION_M, ROUGH_FINE_SHARE)
        spacing, corr, fine = rough_field or shipped
        return rough(seed, mean_slope_deg=rough_slope_deg, spacing_m=spacing,
                     correlation_m=corr, fine_share=fine)  # fmt: skip
    if kind == "ascent":
        return ascent(slope_deg, seed)
    raise ConfigError(f"unknown terrain {kind!r}; choose flat, rough or ascent")


def triangles(t: Terrain, box: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The terrain under ``box`` (xmin, xmax, ymin, ymax) as triangles: points ``[m, 3]`` and
    vertex indices ``[3k]`` (a scene's ground, ``onboard.mcap_export``); flat: two triangles."""
    x0, x1, y0, y1 = box
    if t.heights_m is None:
        pts = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
        return pts, np.array([0, 1, 2, 0, 2, 3])
    s, (ox, oy) = t.spacing_m, t.origin_m
    nx, ny = t.heights_m.shape
    i0, i1 = (int(np.clip(np.floor((v - ox) / s), 0, nx - 1)) for v in (x0, x1 + s))
    j0, j1 = (int(np.clip(np.floor((v - oy) / s), 0, ny - 1)) for v in (y0, y1 + s))
    h = t.heights_m[i0 : i1 + 1, j0 : j1 + 1]
    X, Y = np.meshgrid(
        ox + s * np.arange(i0, i1 + 1), oy + s * np.arange(j0, j1 + 1), indexing="ij"
    )
    pts = np.stack([X.ravel(), Y.ravel(), h.ravel()], axis=1)
    idx = np.arange(h.size).reshape(h.shape)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    tris = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1), np.stack([a, c, d], -1).reshape(-1)]
    )
    return pts, tris


def write_obj(t: Terrain, path: Path) -> None:
    """Write the terrain's triangulation as a Wavefront OBJ (outward normals up)."""
    assert t.heights_m is not None
    h = t.heights_m
    nx, ny = h.shape
    xs = t.origin_m[0] + t.spacing_m * np.arange(nx)
    ys = t.origin_m[1] + t.spacing_m * np.arange(ny)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    verts = np.stack([X.ravel(), Y.ravel(), h.ravel()], axis=1)
    idx = np.arange(nx * ny).reshape(nx, ny) + 1  # OBJ is 1-based
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    tris = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    with open(path, "w") as fh:
        fh.write("# superball terrain\n")
        np.savetxt(fh, verts, fmt="v %.5f %.5f %.5f")
        np.savetxt(fh, tris, fmt="f %d %d %d")


def mesh_file(t: Terrain) -> Path:
    """The terrain's OBJ in a cache directory, written once per distinct terrain."""
    assert t.heights_m is not None
    key = hashlib.sha256(
        t.heights_m.tobytes() + repr((t.origin_m, t.spacing_m)).encode()
    ).hexdigest()[:16]
    root = Path(
        os.environ.get("SUPERBALL_CACHE", Path(tempfile.gettempdir()) / "superball-terrain")
    )
    root.mkdir(parents=True, exist_ok=True)
    path = root / f"{t.kind}-{key}.obj"
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        write_obj(t, tmp)
        tmp.replace(path)  # atomic: parallel workers never see a half-written file
    return path
