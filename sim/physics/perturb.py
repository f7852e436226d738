"""Named reality-gap perturbations of the simulated robot (``docs/robustness.md``).

A ``Perturbation`` holds one *scale* per named perturbation: 0 off, 1 its nominal size, 2 twice
that. The nominal sizes are the constants below; ``NOMINAL`` writes each one down with its source
(the paper by section, our calibration results in ``docs/calibration.md``, the NTRT model facts in
``docs/platform-facts.md`` section 1 and ``docs/sim.md``) or says that it is our choice.
``sim.physics.reality_gap.RealityGap`` applies them to an ``Episode`` (``Episode(perturb=...)``); every
random draw comes from the reset seed, so a trial is reproducible and trials differ.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, fields

from onboard.constants import PID_PERIOD_S
from sim.physics.errors import ConfigError

# --- nominal sizes (scale 1) -------------------------------------------------------------------
NOISE_GAIN = 2.0  # sensor_noise: white-noise sigmas x (1 + NOISE_GAIN * scale) over NoiseParams()
GYRO_BIAS_RAD_S = 0.01  # gyro_bias: extra per-reset bias sigma, per axis
ACCEL_BIAS_M_S2 = 0.1  # ... and the accelerometer's
IMU_MOUNT_DEG = 3.0  # imu_mount: clocking uniform in +-3 deg, tilt up to 3 deg (mount_errors)
SPOOL_RADIUS_FRAC = 0.0034  # spool: r0 uniform in +-0.34 %
SPOOL_LAYER_FRAC = 0.049  # ... kappa in +-4.9 %
SPOOL_OFFSET_M = 0.0006  # ... L_zero in +-0.6 mm
MASS_FRAC = 0.10  # mass: each bar's mass (and inertia) x (1 + U(+-10 %))
FRICTION_FRAC = 0.25  # friction: the contact's coefficient x (1 + U(+-25 %))
STIFFNESS_FRAC = 0.25  # cable_stiffness: k x (1 + U(+-25 %))
DAMPING_FRAC = 0.5  # cable_damping: c x (1 + U(+-50 %))
MOTOR_P_LAG_S = 0.078  # motor: 1/kp of the wizard's spool PID for a 50 ms motor (kp 12.9)
MOTOR_TAU_S = (0.03, 0.08)  # ... plus a first-order motor, tau uniform in 30-80 ms per spool
CAN_DROP_P = 0.05  # can_drop: a control tick's new target is lost with this probability
CAN_LATE_P = 0.10  # ... or arrives CAN_LATE_S late with this one
CAN_LATE_S = PID_PERIOD_S  # one sensor (PID) period


@dataclass(frozen=True)
class Nominal:
    """What scale 1 of a perturbation means, when it is drawn, and where its size comes from."""

    size: str
    drawn: str
    source: str


NOMINAL: dict[str, Nominal] = {
    "sensor_noise": Nominal(
        f"encoder, accelerometer and gyro white-noise sigmas x (1 + {NOISE_GAIN:g} scale) over "
        "NoiseParams() (0.002 rad, 0.05 m/s^2, 0.005 rad/s): x3 at scale 1",
        "fixed",
        "choice: NoiseParams has no measurement behind it (docs/sim.md, Sensors); the gap is a "
        "noisier robot than that model",
    ),
    "gyro_bias": Nominal(
        f"extra bias sigma {GYRO_BIAS_RAD_S:g} rad/s (gyro) and {ACCEL_BIAS_M_S2:g} m/s^2 "
        "(accelerometer) per axis, on top of NoiseParams' 0.002 / 0.05",
        "per reset, per module",
        "choice: 5x / 2x NoiseParams' bias sigmas; 0.1 m/s^2 tilts the sensed gravity by 0.6 deg; "
        "neither the paper nor our files measure the modules' offsets",
    ),
    "imu_mount": Nominal(
        f"IMU mounting error: clocking uniform in +-{IMU_MOUNT_DEG:g} deg about the bar, tilt up "
        f"to {IMU_MOUNT_DEG:g} deg (sim.physics.sensors.mount_errors), about 2 deg on average",
        "per reset, per module",
        "docs/calibration.md step 6: the wizard finds the mountings to 2 deg (mean), 2.4-5.1 deg "
        "on perturbed_imus(7); the evaluation's fusion reads the modules as designed",
    ),
    "spool": Nominal(
        f"true spools around the nominal SpoolParams the fusion assumes: r0 +-{100 * SPOOL_RADIUS_FRAC:g} %, "
        f"kappa +-{100 * SPOOL_LAYER_FRAC:g} %, L_zero +-{1000 * SPOOL_OFFSET_M:g} mm (uniform); "
        "encoders read the true spools and commands are wound through them",
        "per reset, per spool",
        "docs/calibration.md, Measured: the worst spool's error after the wizard's 4 rounds "
        "(r0 0.34 %, kappa 4.9 %, L_zero 0.04 % of 1.5 m); the uncalibrated robot there "
        "(+-10 %, +-50 %, +-20 mm) is about scale 30",
    ),
    "mass": Nominal(
        f"each bar's mass and inertia x (1 + U(+-{100 * MASS_FRAC:g} %))",
        "per reset, per bar",
        "docs/platform-facts.md section 1: the NTRT SBv2 models give 6.2 kg (2019-20) and 5.8 kg "
        "(2017) per bar, 6.5 % apart; rounded up to 10 %",
    ),
    "friction": Nominal(
        f"end cap-ground friction coefficient (1.0) x (1 + U(+-{100 * FRICTION_FRAC:g} %))",
        "per reset, one value",
        "choice: NTRT uses 0.99 (docs/sim.md); paper Sec. 6.2: the robot's compliant softball end "
        "caps are not modelled and may grip differently; no measurement",
    ),
    "cable_stiffness": Nominal(
        f"cable stiffness (4000 N/m) x (1 + U(+-{100 * STIFFNESS_FRAC:g} %)); the commanded rest "
        "lengths stay, so the pretension changes with it",
        "per reset, all cables",
        "choice: paper Sec. 8.1: the spool model was tuned by hand for 'possible differences in "
        "cable elasticity'; the NTRT SBv2 models differ 2.5x (1600 / 4000 N/m, "
        "docs/platform-facts.md section 1), a redesign rather than a tolerance",
    ),
    "cable_damping": Nominal(
        f"cable damping (1000 N s/m) x (1 + U(+-{100 * DAMPING_FRAC:g} %))",
        "per reset, all cables",
        "choice: the least known cable parameter (NTRT SBv2 models: 80 and 1000 N s/m, "
        "docs/platform-facts.md section 1)",
    ),
    "motor": Nominal(
        "the cables follow the command as a P loop of time constant tau = scale x (1/kp + motor "
        f"tau): {1000 * MOTOR_P_LAG_S:g} ms + U({1000 * MOTOR_TAU_S[0]:g}-"
        f"{1000 * MOTOR_TAU_S[1]:g} ms) per spool, within the Table 2 rate limit as before",
        "per reset, per spool",
        "docs/calibration.md: the wizard's PID rule gives kp 12.9 rad/s per rad for a 50 ms motor "
        "(sim.hardware.robot_bus.MOTOR_TAU_S), its test robot has motor taus of 30-80 ms; 8 cm/s x 0.13 s = "
        "10 mm, the HIL's RMS lag of the rest lengths behind their commands (10.1 mm); the rate "
        "stays paper Table 2's Hardware rate (Sec. 6.2)",
    ),
    "can_drop": Nominal(
        f"per control tick the new rest-length target is lost (p {CAN_DROP_P:g} x scale: the "
        f"previous target stays) or arrives {1000 * CAN_LATE_S:g} ms late (p {CAN_LATE_P:g} x scale)",
        "per control tick",
        "choice: docs/bus.md: the firmware takes a command after up to two lost frames and holds "
        "after 100 ms without one; no loss rate was measured",
    ),
}


@dataclass(frozen=True)
class Perturbation:
    """Scales of the named reality-gap perturbations (0 off, 1 nominal: ``NOMINAL``)."""

    sensor_noise: float = 0.0
    gyro_bias: float = 0.0
    imu_mount: float = 0.0
    spool: float = 0.0
    mass: float = 0.0
    friction: float = 0.0
    cable_stiffness: float = 0.0
    cable_damping: float = 0.0
    motor: float = 0.0
    can_drop: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not math.isfinite(value)
                or value < 0
            ):
                raise ConfigError(
                    f"perturbation {f.name}: the scale must be a finite number >= 0, got {value!r}"
                )
            object.__setattr__(self, f.name, float(value))

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_pairs(cls, pairs: Iterable[tuple[str, float]]) -> Perturbation:
        """From ``(name, scale)`` pairs; an unknown or repeated name is refused."""
        values: dict[str, float] = {}
        for name, scale in pairs:
            if name not in cls.names():
                raise ConfigError(
                    f"unknown perturbation {name!r}; choose from {', '.join(cls.names())}"
                )
            if name in values:
                raise ConfigError(f"perturbation {name!r} given twice")
            values[name] = scale
        return cls(**values)

    def pairs(self) -> tuple[tuple[str, float], ...]:
        """The perturbations that are on, ``(name, scale)`` in field order."""
        return tuple((n, getattr(self, n)) for n in self.names() if getattr(self, n) > 0)

    @property
    def active(self) -> bool:
        return bool(self.pairs())

    def describe(self) -> str:
        return ", ".join(f"{n}={s:g}" for n, s in self.pairs()) or "none"


def parse_pair(text: str) -> tuple[str, float]:
    """``"NAME=SCALE"`` -> ``(name, scale)``, checked against ``Perturbation``."""
    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep:
        raise ConfigError(f"expected NAME=SCALE, got {text!r}")
    try:
        scale = float(value)
    except ValueError:
        raise ConfigError(
            f"perturbation {name}: the scale must be a number, got {value!r}"
        ) from None
    Perturbation.from_pairs([(name, scale)])  # refuses an unknown name or a bad scale
    return name, scale
