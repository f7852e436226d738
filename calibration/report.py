"""Step 5 of the wizard's output: the report (``report.md``, a table per spool, and
``spool_fits.png``)."""

from __future__ import annotations

import datetime as dt
import logging
import math
from pathlib import Path

import numpy as np

from calibration.fit import LAYER_SIGMAS, MotorFit, SpoolFit, layer_precision
from calibration.spools import spool_points
from calibration.state import State
from onboard.calibration_file import PidGains
from onboard.spool import N_SPOOLS

log = logging.getLogger("calibration")


def write_report(
    out_dir: Path,
    fits: list[SpoolFit],
    motors: list[MotorFit],
    gains: list[PidGains],
    track_rms: np.ndarray | None,
    state: State,
    problems: list[str],
) -> Path:
    """``report.md`` and ``spool_fits.png`` in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [
        "| module | L_zero m | r0 mm | kappa m/rad^2 | kappa +- % | residual mm | tau ms | kp | ki "
        "| tracking RMS mm |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    sigma, rel = layer_precision(*spool_points(state))
    for m in range(N_SPOOLS):
        f, mo, g = fits[m], motors[m] if motors else None, gains[m] if gains else None
        rows.append(
            f"| {m} | {f.length_at_zero_m:.4f} | {1000 * f.radius_m:.3f} | {f.layer_m_per_rad:.3e} | "
            f"{100 * LAYER_SIGMAS * rel[m]:.1f} | "
            f"{1000 * f.residual_m:.2f} | {1000 * mo.tau_s if mo else math.nan:.0f} | "
            f"{g.kp if g else math.nan:.2f} | {g.ki if g else math.nan:.2f} | "
            f"{1000 * track_rms[m] if track_rms is not None else math.nan:.2f} |"
        )
    verdict = (
        "**Refused**: " + "; ".join(problems) if problems else "All fits plausible; file written."
    )
    text = "\n".join(
        [
            "# Calibration report",
            "",
            f"Date: {dt.date.today().isoformat()}. Measurements: {len(state.measurements)}. "
            f"Lengths scatter {1000 * sigma:.2f} mm about the fits (pooled); kappa +- is "
            f"{LAYER_SIGMAS:.0f} standard errors of the layering term, relative.",
            "",
            verdict,
            "",
            *rows,
            "",
            "![spool fits](spool_fits.png)",
            "",
        ]
    )
    (out_dir / "report.md").write_text(text)
    try:
        from onboard.plotting import pyplot

        plt = pyplot()

        fig, axes = plt.subplots(4, 6, figsize=(18, 10), sharex=True)
        for m, ax in enumerate(axes.ravel()):
            rows_m = [x for x in state.measurements if x["module"] == m]
            th = np.array([x["theta_rad"] for x in rows_m])
            y = np.array([x["length_m"] for x in rows_m])
            f = fits[m]
            if len(th) and np.isfinite(f.radius_m):
                model = f.length_at_zero_m - f.radius_m * th - 0.5 * f.layer_m_per_rad * th * th
                ax.plot(th, 1000 * (y - model), "o", ms=3)
            ax.axhline(0, color="k", lw=0.5)
            ax.set_title(f"module {m}" + ("" if f.ok else " (!)"), fontsize=9)
        fig.supxlabel("encoder angle, rad")
        fig.supylabel("measured - fitted length, mm")
        fig.tight_layout()
        fig.savefig(out_dir / "spool_fits.png", dpi=80)
        plt.close(fig)
    except Exception as err:  # plotting is a nicety; the report text is what matters
        log.warning("no plot: %s", err)
    return out_dir / "report.md"
