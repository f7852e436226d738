import math

import numpy as np
import pytest

from calibration.fit import fit_motor, fit_spool, pid_gains


def test_spool_fit_recovers_the_model_from_exact_points():
    th = np.repeat([12.0, 58.0, 94.0], 2) + np.arange(6) * 0.3
    truth = (1.512, 0.0093, 1.31e-5)
    length = truth[0] - truth[1] * th - 0.5 * truth[2] * th * th
    f = fit_spool(th, length)
    assert f.ok
    assert f.length_at_zero_m == pytest.approx(truth[0], rel=1e-9)
    assert f.radius_m == pytest.approx(truth[1], rel=1e-9)
    assert f.layer_m_per_rad == pytest.approx(truth[2], rel=1e-6)


def test_spool_fit_refuses_implausible_data_with_the_reason():
    th = np.linspace(10, 95, 8)
    wrong_unit = 1.5 - 0.0089 * th * 10  # lengths read in cm instead of m... radius 89 mm
    assert any("radius" in p for p in fit_spool(th, wrong_unit).problems)
    slip = 1.5 - 0.0089 * th
    slip[3] += 0.02  # one misread length
    assert any("residual" in p for p in fit_spool(th, slip).problems)
    assert "fewer than 4 points" in fit_spool(th[:3], slip[:3]).problems
    assert any(
        "span" in p
        for p in fit_spool(np.linspace(10, 20, 6), 1.5 - 0.0089 * np.linspace(10, 20, 6)).problems
    )


def test_motor_fit_recovers_a_first_order_time_constant():
    dt, tau = 0.02, 0.063
    a = dt / (tau + dt)
    u = np.r_[0.0, np.full(40, 4.0)]
    w = np.zeros(41)
    for k in range(40):
        w[k + 1] = w[k] + a * (u[k] - w[k])
    f = fit_motor(u, w + np.random.default_rng(0).normal(scale=0.01, size=41), dt)
    assert f.ok
    assert f.tau_s == pytest.approx(tau, rel=0.05)
    assert f.gain == pytest.approx(1.0, abs=0.02)
    assert not fit_motor(u, np.zeros(41), dt).ok  # a stalled motor


@pytest.mark.parametrize("tau", [0.03, 0.05, 0.08])
def test_pid_rule_gives_the_phase_margin_it_promises(tau):
    kp, ki, kd = pid_gains(tau, 0.02, phase_margin_deg=50.0)
    wc = kp  # the crossover of kp / (s (tau s + 1)) is near kp for wc tau < 1
    # exact crossover of |kp / (j w (tau j w + 1))| = 1
    lo, hi = 0.1, 100.0
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if kp / (mid * math.hypot(1, tau * mid)) > 1 else (lo, mid)
    wc = lo
    pm = 90 - math.degrees(math.atan(wc * tau) + wc * 0.03)
    assert 45 < pm < 60
    assert ki == pytest.approx(kp * kp / 40)
    assert kd == 0.0
    assert pid_gains(0.08, 0.02)[0] < pid_gains(0.03, 0.02)[0]  # slower motor, lower gain


def test_one_misread_spool_does_not_inflate_the_others_layering_uncertainty():
    """Issue 19: pooling every spool's residuals made one 25 mm outlier give every spool a
    layering uncertainty of several hundred percent."""
    from calibration.fit import layer_precision

    rng = np.random.default_rng(0)
    th = np.tile(np.array([10.0, 55.0, 95.0]), 4) + rng.uniform(0, 2, 12)
    clean = [1.5 - 0.0089 * th - 0.5 * 1.2e-5 * th**2 + rng.normal(0, 3e-4, 12) for _ in range(24)]
    sigma0, rel0 = layer_precision([th] * 24, clean)
    bad = [y.copy() for y in clean]
    bad[9][4] += 0.025
    sigma, rel = layer_precision([th] * 24, bad)
    assert abs(sigma - sigma0) < 0.2 * sigma0
    others = np.delete(rel, 9)
    assert np.all(others < 1.5 * np.delete(rel0, 9)), others.round(2)
