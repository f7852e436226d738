"""The wizard's fits: spool model, motor response, PID gains, and the plausibility rules that
decide whether a calibration may be written (``docs/calibration.md``). Pure numpy."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# plausibility: outside these a fit is refused with the reason (SBv2 design values in brackets)
RADIUS_RANGE_M = (0.005, 0.015)  # (8.9 mm)
LAYER_RANGE_M_PER_RAD = (0.0, 6e-5)  # (1.2e-5)
LENGTH_AT_ZERO_RANGE_M = (1.0, 2.2)  # (1.50 m)
MAX_RESIDUAL_M = 0.002  # a tape measure reads to +-0.5 mm; 2 mm RMS means a misread or a slip
TAU_RANGE_S = (0.005, 0.5)  # (50 ms)
MIN_SPAN_RAD = 40.0  # the layering term needs a long lever


@dataclass(frozen=True)
class SpoolFit:
    length_at_zero_m: float
    radius_m: float
    layer_m_per_rad: float
    residual_m: float  # RMS
    points: int
    problems: tuple[str, ...]  # empty: plausible

    @property
    def ok(self) -> bool:
        return not self.problems


def _design(th: np.ndarray) -> np.ndarray:
    return np.stack([np.ones_like(th), -th, -0.5 * th * th], axis=1)


def _finite_points(theta_rad: object, length_m: object) -> tuple[np.ndarray, np.ndarray]:
    th = np.asarray(theta_rad, dtype=np.float64)
    y = np.asarray(length_m, dtype=np.float64)
    ok = np.isfinite(th) & np.isfinite(y)
    return th[ok], y[ok]


def _solve(th: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The spool model's design matrix and least-squares coefficients (L_zero, r0, kappa)."""
    x = _design(th)
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return x, coef


def fit_spool(theta_rad: np.ndarray, length_m: np.ndarray) -> SpoolFit:
    """Least squares of L = L_zero - r0 theta - kappa theta^2 / 2 (``onboard.spool``) to
    (encoder angle, measured rest length) pairs; the plausibility problems, if any, say why."""
    if np.shape(theta_rad) != np.shape(length_m) or np.ndim(theta_rad) != 1:
        raise ValueError("theta and length must be 1-D and of one length")
    problems: list[str] = []
    th, y = _finite_points(theta_rad, length_m)
    if len(th) < 4:
        return SpoolFit(math.nan, math.nan, math.nan, math.nan, len(th), ("fewer than 4 points",))
    if np.ptp(th) < MIN_SPAN_RAD:
        problems.append(f"the points span {np.ptp(th):.0f} rad, need >= {MIN_SPAN_RAD:.0f}")
    x, coef = _solve(th, y)
    l0, r0, kappa = (float(c) for c in coef)
    resid = float(np.sqrt(np.mean((x @ coef - y) ** 2)))
    if not RADIUS_RANGE_M[0] <= r0 <= RADIUS_RANGE_M[1]:
        problems.append(
            f"radius {1000 * r0:.2f} mm outside {1000 * RADIUS_RANGE_M[0]:.0f}-{1000 * RADIUS_RANGE_M[1]:.0f} mm"
        )
    if not LAYER_RANGE_M_PER_RAD[0] <= kappa <= LAYER_RANGE_M_PER_RAD[1]:
        problems.append(
            f"layering {kappa:.3g} m/rad^2 outside {LAYER_RANGE_M_PER_RAD[0]:g}-{LAYER_RANGE_M_PER_RAD[1]:g}"
        )
    if not LENGTH_AT_ZERO_RANGE_M[0] <= l0 <= LENGTH_AT_ZERO_RANGE_M[1]:
        problems.append(
            f"length at encoder zero {l0:.3f} m outside {LENGTH_AT_ZERO_RANGE_M[0]}-{LENGTH_AT_ZERO_RANGE_M[1]} m"
        )
    if resid > MAX_RESIDUAL_M:
        problems.append(
            f"RMS residual {1000 * resid:.1f} mm > {1000 * MAX_RESIDUAL_M:.0f} mm (a misread length?)"
        )
    return SpoolFit(l0, r0, kappa, resid, len(th), tuple(problems))


# the layering term is known "to within the tolerance" when this many standard errors fit in it
LAYER_SIGMAS = 3.0
LAYER_FLOOR_M_PER_RAD = 1e-6  # relative errors are taken against at least this much layering


def layer_precision(
    thetas: list[np.ndarray], lengths: list[np.ndarray]
) -> tuple[float, np.ndarray]:
    """How well the spool fits know their layering term: the measurement sigma pooled over the
    spools (one rule, one technician), and per spool the 1-sigma standard error of kappa
    relative to the fitted kappa (``sigma sqrt((X'X)^-1)_kk / kappa``, inf below 4 points). The
    wizard measures more rounds until ``LAYER_SIGMAS`` of it fit in its tolerance.

    The pooled sigma is the median of the spools' own residual variances (each spool's rss over
    its degrees of freedom): a misread length makes its own spool's fit fail (``fit_spool``),
    and must not inflate every other spool's uncertainty, as pooling all residuals did (one
    25 mm outlier: 900 % on every spool)."""
    variances: list[float] = []
    per: list[tuple[float, float] | None] = []
    for th_in, y_in in zip(thetas, lengths, strict=True):
        th, y = _finite_points(th_in, y_in)
        if len(th) < 4:
            per.append(None)
            continue
        x, coef = _solve(th, y)
        variances.append(float(np.sum((x @ coef - y) ** 2)) / (len(th) - 3))
        per.append((float(np.linalg.pinv(x.T @ x)[2, 2]), float(coef[2])))
    dof = len(variances)
    sigma = math.sqrt(float(np.median(variances))) if dof else math.nan
    rel = np.array(
        [
            math.inf
            if v is None or not dof
            else sigma * math.sqrt(max(v[0], 0.0)) / max(abs(v[1]), LAYER_FLOOR_M_PER_RAD)
            for v in per
        ]
    )
    return sigma, rel


@dataclass(frozen=True)
class MotorFit:
    tau_s: float
    gain: float  # steady-state motor velocity per commanded velocity
    residual_rad_s: float
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.problems


def fit_motor(command_rad_s: np.ndarray, velocity_rad_s: np.ndarray, dt_s: float) -> MotorFit:
    """First-order response from a step test sampled every ``dt_s``: the least-squares fit of
    w[k+1] = w[k] + a (g u[k] - w[k]), tau = dt (1 - a) / a (the discretisation the modules'
    velocity loop behaves like; ``docs/calibration.md``)."""
    u = np.asarray(command_rad_s, dtype=np.float64)
    w = np.asarray(velocity_rad_s, dtype=np.float64)
    if len(u) != len(w) or len(w) < 5:
        return MotorFit(math.nan, math.nan, math.nan, ("too few samples",))
    # w[k+1] - w[k] = (a g) u[k] - a w[k]: linear in (a g, a)
    x = np.stack([u[:-1], -w[:-1]], axis=1)
    dy = np.diff(w)
    (ag, a), *_ = np.linalg.lstsq(x, dy, rcond=None)
    problems: list[str] = []
    if not 0 < a <= 1:
        return MotorFit(math.nan, math.nan, math.nan, (f"no first-order response (a = {a:.3g})",))
    tau = float(dt_s * (1 - a) / a)
    gain = float(ag / a)
    resid = float(np.sqrt(np.mean((x @ np.array([ag, a]) - dy) ** 2)))
    if not TAU_RANGE_S[0] <= tau <= TAU_RANGE_S[1]:
        problems.append(
            f"time constant {1000 * tau:.0f} ms outside {1000 * TAU_RANGE_S[0]:.0f}-{1000 * TAU_RANGE_S[1]:.0f} ms"
        )
    if not 0.8 <= gain <= 1.2:
        problems.append(
            f"steady-state gain {gain:.2f} (expected about 1: motor slipping or stalled?)"
        )
    return MotorFit(tau, gain, resid, tuple(problems))


def pid_gains(
    tau_s: float, period_s: float, phase_margin_deg: float = 35.0
) -> tuple[float, float, float]:
    """The tuning rule (``docs/calibration.md``): the spool angle is the integral of a first-order
    motor, G(s) = 1 / (s (tau s + 1)), behind one control period of delay. kp is the crossover
    frequency wc of kp G at the wanted phase margin, 90 - atan(wc tau) - wc * 1.5 period = PM
    (35 degrees: the loaded robot follows its moving setpoints better with more gain; RMS error in
    the hardware-in-the-loop run 12.0 / 11.0 / 10.5 mm at 50 / 40 / 35 degrees, and the bench
    tracking test stays well damped);
    ki = kp wc / 40 (the integral corner two octaves and more below crossover, costing under 2
    degrees: it only has to remove offsets, and a larger ki made the loaded robot's cables
    overshoot: 19 mm RMS against 10 mm in the hardware-in-the-loop run at kp wc / 10);
    kd = 0 (the motor's own lag already gives the damping). Returns (kp, ki, kd)."""
    delay = 1.5 * period_s  # one period of command delay plus half a period of zero-order hold
    target = math.radians(90.0 - phase_margin_deg)

    def lag(wc: float) -> float:
        return math.atan(wc * tau_s) + wc * delay

    lo, hi = 1e-3, 1e3
    for _ in range(100):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if lag(mid) < target else (lo, mid)
    wc = math.sqrt(lo * hi)
    return wc, wc * wc / 40.0, 0.0
