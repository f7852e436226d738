"""Spool model: spool rotation <-> cable rest length, with cable layering (paper Sec. 8.1).

As cable winds on, the effective spool radius grows with the wound angle; modelled as a radius
that grows linearly with angle, r(theta) = r0 + kappa * theta, so the wound length is
r0 theta + kappa theta^2 / 2 and

    L(theta) = L_zero - r0 * theta - kappa * theta^2 / 2

(theta in rad, increasing theta shortens the cable). ``kappa = 0`` is the linear model used on
SBv2. Per-spool parameters: ``radius_m`` (r0), ``layer_m_per_rad`` (kappa) and
``length_at_zero_m`` (L_zero, the rest length at encoder angle 0; absorbs the encoder offset).
Pure numpy: the onboard service, the simulator and the calibration wizard all use it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_SPOOLS = 24
NOMINAL_RADIUS_M = 0.0089
NOMINAL_LAYER_M_PER_RAD = 1.2e-5  # 1.5 mm cable on a 30 mm wide drum: d^2 / (2 pi w)
NOMINAL_LENGTH_AT_ZERO_M = 1.50  # encoder zero just beyond the 0.75 b bound (1.455 m)


@dataclass(frozen=True, eq=False)
class SpoolParams:
    """Parameters of the 24 spools, each ``[24]``."""

    radius_m: np.ndarray
    layer_m_per_rad: np.ndarray
    length_at_zero_m: np.ndarray

    def __post_init__(self) -> None:
        for name in ("radius_m", "layer_m_per_rad", "length_at_zero_m"):
            value = np.array(getattr(self, name), dtype=np.float64)
            if value.shape != (N_SPOOLS,):
                raise ValueError(f"SpoolParams.{name} must have shape (24,), got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"SpoolParams.{name} must be finite")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if np.any(self.radius_m <= 0) or np.any(self.layer_m_per_rad < 0):
            raise ValueError("spool radius must be > 0 and layering >= 0")

    @classmethod
    def nominal(cls) -> SpoolParams:
        return cls(
            np.full(N_SPOOLS, NOMINAL_RADIUS_M),
            np.full(N_SPOOLS, NOMINAL_LAYER_M_PER_RAD),
            np.full(N_SPOOLS, NOMINAL_LENGTH_AT_ZERO_M),
        )

    def perturbed(
        self,
        rng: np.random.Generator,
        radius_frac: float = 0.1,
        layer_frac: float = 0.5,
        offset_m: float = 0.02,
    ) -> SpoolParams:
        """A copy with every spool's parameters drawn around these (a robot that needs calibrating)."""
        return SpoolParams(
            self.radius_m * (1 + rng.uniform(-radius_frac, radius_frac, N_SPOOLS)),
            self.layer_m_per_rad * (1 + rng.uniform(-layer_frac, layer_frac, N_SPOOLS)),
            self.length_at_zero_m + rng.uniform(-offset_m, offset_m, N_SPOOLS),
        )

    def rest_length(self, angle_rad: np.ndarray) -> np.ndarray:
        """Rest length, m, at spool angle ``[..., 24]`` rad."""
        th = np.asarray(angle_rad, dtype=np.float64)
        return self.length_at_zero_m - self.radius_m * th - 0.5 * self.layer_m_per_rad * th * th

    def angle(self, rest_length_m: np.ndarray) -> np.ndarray:
        """Spool angle, rad, giving rest length ``[..., 24]`` m (inverse of ``rest_length``)."""
        wound = self.length_at_zero_m - np.asarray(rest_length_m, dtype=np.float64)
        r0, k = self.radius_m, self.layer_m_per_rad
        disc = np.maximum(r0 * r0 + 2.0 * k * wound, 0.0)
        # (sqrt(r0^2 + 2 k w) - r0) / k, written stably for small k
        return 2.0 * wound / (r0 + np.sqrt(disc))

    def rate_m_per_rad(self, angle_rad: np.ndarray) -> np.ndarray:
        """dL/dtheta magnitude at a spool angle: the effective radius r0 + kappa theta, m/rad."""
        return self.radius_m + self.layer_m_per_rad * np.asarray(angle_rad, dtype=np.float64)
