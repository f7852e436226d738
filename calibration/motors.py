"""Steps 3 and 4 of the wizard: the motors' step response and the tracking test with the new
gains and spool models (the maths: ``calibration.fit``)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.fit import MotorFit, fit_motor, pid_gains
from calibration.link import PERIOD_S
from calibration.prompts import Prompter
from onboard.calibration_file import NOMINAL_PID, PidGains, pid_arrays
from onboard.pid import SpoolPid
from onboard.spool import N_SPOOLS, SpoolParams

log = logging.getLogger("calibration")

WAVE_AMPLITUDE_M, WAVE_PERIOD_S = 0.05, 8.0  # tracking test


@dataclass(frozen=True)
class MotorResponse:
    """Step 3's result: each module's first-order fit, and the recorded step."""

    fits: list[MotorFit]
    command_rad_s: np.ndarray  # [samples, 24] the velocity step sent
    measured_rad_s: np.ndarray  # [samples, 24] the encoders' velocity

    def problems(self) -> list[str]:
        return [
            f"module {m} motor: {'; '.join(f.problems)}"
            for m, f in enumerate(self.fits)
            if not f.ok
        ]

    def gains(self, period_s: float) -> list[PidGains]:
        """The PID gains of every module from its fit (``gains_for``)."""
        return [gains_for(f, period_s) for f in self.fits]


@dataclass(frozen=True)
class Tracking:
    """Step 4's result."""

    rms_m: np.ndarray  # [24] RMS rest-length error after the first half second
    error_m: np.ndarray  # [samples, 24] the error series

    def failures(self, gains: list[PidGains]) -> np.ndarray:
        """The modules whose error is a failure (``tracking_failures``)."""
        return tracking_failures(self.rms_m, np.array([g.kp for g in gains]))


def motor_response(link: Any, ui: Prompter) -> MotorResponse:
    """Step 3: a velocity step on every spool at once."""
    ui.say("\n== Step 3/6: motor response ==")
    nominal = SpoolParams.nominal()
    link.move_to(nominal.angle(np.full(N_SPOOLS, 1.1)))
    cmd, meas = link.step_test(np.ones(N_SPOOLS, dtype=bool), 4.0, 0.8)
    fits = [fit_motor(cmd[:, m], meas[:, m], PERIOD_S) for m in range(N_SPOOLS)]
    taus = [f.tau_s for f in fits]
    ui.say(f"  time constants {1000 * np.nanmin(taus):.0f}-{1000 * np.nanmax(taus):.0f} ms")
    return MotorResponse(fits, cmd, meas)


def tracking_test(link: Any, ui: Prompter, spools: SpoolParams, gains: list[PidGains]) -> Tracking:
    """Step 4: follow a rest-length wave (50 mm amplitude, 8 s period: at most 40 mm/s, half the
    Normal rate limit) for 10 s with the new gains and models."""
    ui.say("\n== Step 4/6: tracking test ==")
    mid = 1.0
    link.move_to(spools.angle(np.full(N_SPOOLS, mid)))
    pid = SpoolPid(**pid_arrays(gains))
    phase = np.linspace(0, 2 * np.pi, N_SPOOLS, endpoint=False)

    def theta(s: float) -> np.ndarray:
        wave = np.sin(2 * np.pi * s / WAVE_PERIOD_S + phase) * min(1.0, s)
        return spools.angle(mid + WAVE_AMPLITUDE_M * wave)

    err_rad = link.track(theta, 10.0, pid, np.ones(N_SPOOLS, dtype=bool))
    rate = spools.rate_m_per_rad(link.table.encoder_rad)
    err_m = err_rad * rate[None, :]
    rms = np.sqrt(np.mean(err_m[25:] ** 2, axis=0))  # after the first half second
    ui.say(f"  RMS rest-length error {1000 * rms.min():.1f}-{1000 * rms.max():.1f} mm")
    return Tracking(rms, err_m)


def gains_for(motor: MotorFit, period_s: float) -> PidGains:
    """The PID gains of a module from its step response (``calibration.fit.pid_gains``); the
    nominal gains for a motor whose fit is refused (the calibration is refused then anyway)."""
    if not motor.ok:
        return NOMINAL_PID
    kp, ki, kd = pid_gains(motor.tau_s, period_s)
    return PidGains(kp, ki, kd, NOMINAL_PID.max_velocity_rad_s)


def tracking_failures(track_rms_m: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """The modules whose tracking error is a failure: a P-dominated position loop lags a wave of
    speed amplitude A w by A w / kp, so the expected RMS is that over sqrt 2; more than twice it
    (plus 1 mm of measurement) fails."""
    lag_rms = WAVE_AMPLITUDE_M * (2 * np.pi / WAVE_PERIOD_S) / np.asarray(kp) / np.sqrt(2)
    return np.flatnonzero(np.asarray(track_rms_m) > 2 * lag_rms + 0.001)
