"""Physical parameters of SBv2 and the named systems of the paper's Table 2.

The paper gives the bar length, the actuation bounds and rates and gravity; the rest is chosen from
the public NTRT models of SUPERball (docs/platform-facts.md section 1), recorded in ``docs/sim.md``:

* bar: the NTRT SBv2 (2019-20) mass budget, about 6.2 kg per bar (two 2.4 kg motor blocks near the
  ends, two 0.2 kg end caps, 1.0 kg of tube), 37 kg in all.
* cables: the same model's k = 4000 N/m, c = 1000 N s/m with NTRT's damping cap (the damping force
  never exceeds the elastic one), 380 N pretension in the neutral shape and a 1500 N motor limit.
  It is the model of the paper's era and it keeps the 1 ms explicit step stable.
* contact: end-cap spheres of 8 cm radius and the tube between them (a 3 cm capsule: NTRT's rods
  collide along their length too), friction 1.0 (NTRT uses 0.99), no restitution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from onboard.constants import BAR_LENGTH_M, REST_MAX_B, REST_MIN_B
from sim.physics.errors import ConfigError


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class BarParams:
    length_m: float = BAR_LENGTH_M
    tube_mass_kg: float = 1.0
    motor_mass_kg: float = 2.4  # per motor block, two per bar
    motor_inset_m: float = 0.15  # motor block centre, measured in from the bar end
    motor_radius_m: float = 0.06
    endcap_mass_kg: float = 0.2
    endcap_radius_m: float = 0.08  # contact sphere
    # the tube's contact capsule, end cap to end cap (0: the end caps alone touch the ground,
    # and a bar passes through a Rough hill between them); our choice, the paper gives none
    tube_radius_m: float = 0.03
    roll_damping_n_m_s: float = 0.2  # about the bar axis; see sim.physics.kernel.cable_step
    roll_stiffness_n_m_rad: float = 20.0  # holds the bar's roll (off-axis cable attachment)

    def __post_init__(self) -> None:
        for name in ("length_m", "tube_mass_kg", "motor_mass_kg", "endcap_mass_kg"):
            _positive(name, getattr(self, name))
        _positive("endcap_radius_m", self.endcap_radius_m)
        if not 0 <= self.tube_radius_m < self.endcap_radius_m:
            raise ConfigError("tube_radius_m must be in [0, endcap_radius_m)")
        if not 0 <= self.motor_inset_m < self.length_m / 2:
            raise ConfigError("motor_inset_m must lie within half a bar")

    @property
    def mass_kg(self) -> float:
        return self.tube_mass_kg + 2 * self.motor_mass_kg + 2 * self.endcap_mass_kg

    @property
    def inertia_kg_m2(self) -> tuple[float, float]:
        """(transverse, axial) moments of inertia about the bar centre."""
        h = self.length_m / 2
        d = h - self.motor_inset_m
        transverse = (
            self.tube_mass_kg * self.length_m**2 / 12
            + 2 * self.motor_mass_kg * (d**2 + self.motor_radius_m**2 / 4)
            + 2 * self.endcap_mass_kg * h**2
        )
        axial = self.motor_mass_kg * self.motor_radius_m**2 + 1e-3  # two blocks: 2 * m r^2 / 2
        return transverse, axial


@dataclass(frozen=True)
class CableParams:
    stiffness_n_m: float = 4000.0
    damping_n_s_m: float = 1000.0
    pretension_n: float = 380.0
    max_tension_n: float = 1500.0

    def __post_init__(self) -> None:
        for name in ("stiffness_n_m", "pretension_n", "max_tension_n"):
            _positive(name, getattr(self, name))
        if self.damping_n_s_m < 0:
            raise ConfigError("damping_n_s_m must be >= 0")


@dataclass(frozen=True)
class SystemParams:
    """A named system of Table 2: gravity and actuation rate."""

    name: str
    gravity_m_s2: float
    rate_m_s: float

    def __post_init__(self) -> None:
        _positive("gravity_m_s2", self.gravity_m_s2)
        _positive("rate_m_s", self.rate_m_s)


HARDWARE = SystemParams("Hardware", 9.8, 0.08)
NORMAL = SystemParams("Normal", 9.8, 0.08)
FAST = SystemParams("Fast", 9.8, 0.30)
LOWGRAV = SystemParams("LowGrav", 2.0, 0.08)
LGFAST = SystemParams("LGFast", 2.0, 0.30)
SYSTEMS = {s.name.lower(): s for s in (HARDWARE, NORMAL, FAST, LOWGRAV, LGFAST)}
SYSTEM_NAMES = tuple(SYSTEMS)  # what a --system option takes


def system(name: str) -> SystemParams:
    """A named system by name, case-insensitive."""
    try:
        return SYSTEMS[name.lower()]
    except KeyError:
        raise ConfigError(f"unknown system {name!r}; choose from {sorted(SYSTEMS)}") from None


@dataclass(frozen=True)
class RobotParams:
    bar: BarParams = field(default_factory=BarParams)
    cable: CableParams = field(default_factory=CableParams)
    rest_min_b: float = REST_MIN_B
    rest_max_b: float = REST_MAX_B
    friction: float = 1.0

    def __post_init__(self) -> None:
        if not 0 < self.rest_min_b < self.rest_max_b:
            raise ConfigError("need 0 < rest_min_b < rest_max_b")
        if self.friction < 0:
            raise ConfigError("friction must be >= 0")

    @property
    def b(self) -> float:
        return self.bar.length_m

    @property
    def rest_bounds_m(self) -> tuple[float, float]:
        return self.rest_min_b * self.b, self.rest_max_b * self.b

    @property
    def neutral_rest_length_m(self) -> float:
        """Rest length giving the pretension in the neutral shape (cable length sqrt(6)/4 b)."""
        return math.sqrt(6) / 4 * self.b - self.cable.pretension_n / self.cable.stiffness_n_m


@dataclass(frozen=True)
class SimConfig:
    """How a world is simulated."""

    system: SystemParams = NORMAL
    robot: RobotParams = field(default_factory=RobotParams)
    physics_dt_s: float = 0.001
    control_dt_s: float = 0.1
    collision_detector: str = "bullet"
    max_speed_m_s: float = 50.0  # above this the state counts as blown up

    def __post_init__(self) -> None:
        _positive("physics_dt_s", self.physics_dt_s)
        _positive("control_dt_s", self.control_dt_s)
        n = self.control_dt_s / self.physics_dt_s
        if abs(n - round(n)) > 1e-6:
            raise ConfigError("control_dt_s must be a whole number of physics steps")
        if self.collision_detector not in ("bullet", "ode", "dart"):
            raise ConfigError(
                "collision_detector must be 'bullet', 'ode' or 'dart' (FCL loses spheres in meshes)"
            )

    @property
    def substeps(self) -> int:
        return round(self.control_dt_s / self.physics_dt_s)

    def with_system(self, s: SystemParams) -> SimConfig:
        return replace(self, system=s)
