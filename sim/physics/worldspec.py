"""The world an episode runs in, as a picklable description (``WorldSpec``): the system, the
terrain and its field, the IMU mounting and the reality-gap perturbations. Every worker process
(``toolchain.pool``, ``toolchain.ray_backend``) builds the same Episode from it."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from onboard.schema import ConfigError, NonNegInt, convert
from sim.physics.terrain import ASCENT_MAX_SLOPE_DEG, ROUGH_FIELD_KEYS, ROUGH_MEAN_SLOPE_DEG


@dataclass(frozen=True)
class _WorldToml:
    """A world as a training config's top-level keys write it (``docs/training.md``)."""

    system: str = "normal"
    terrain: str = "flat"
    terrain_seed: NonNegInt = 0
    slope_deg: float = 25.0
    rough_slope_deg: float = ROUGH_MEAN_SLOPE_DEG
    rough_field: dict[str, float] = field(default_factory=dict)  # {spacing_m, correlation_m, ...}
    perturb: dict[str, float] = field(default_factory=dict)  # name = scale


WORLD_KEYS = frozenset(f.name for f in fields(_WorldToml))  # a config's keys of the world


@dataclass(frozen=True)
class WorldSpec:
    """Enough to build the same Episode in every worker (picklable). Checked when made
    (``ValueError`` naming the field): a known system and terrain, slopes in range, a Rough
    field only on Rough, known perturbations with valid scales."""

    system: str = "normal"
    terrain: str = "flat"
    terrain_seed: int = 0
    slope_deg: float = 25.0
    rough_slope_deg: float = ROUGH_MEAN_SLOPE_DEG  # rough: the mean facet slope (paper: 44)
    # rough: another field's (grid spacing m, correlation length m, 0.25 m share); None: shipped
    rough_field: tuple[float, float, float] | None = None
    # a robot whose IMUs are not mounted as designed (sim.physics.sensors.mount_errors); None: as designed
    imu_mount_seed: int | None = None
    imu_clocking_deg: float = 20.0
    imu_tilt_deg: float = 3.0
    # reality-gap perturbations, (name, scale) pairs of sim.physics.perturb.Perturbation; (): none
    perturb: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        from sim.physics.params import SYSTEMS
        from sim.physics.terrain import TERRAINS, check_rough_field

        if self.system.lower() not in SYSTEMS:
            raise ValueError(f"system must be one of {sorted(SYSTEMS)}, got {self.system!r}")
        if self.terrain not in TERRAINS:
            raise ValueError(f"terrain must be one of {sorted(TERRAINS)}, got {self.terrain!r}")
        if not 0 < self.rough_slope_deg < 80:
            raise ValueError(f"rough_slope_deg must be in (0, 80), got {self.rough_slope_deg}")
        if not 0 < self.slope_deg < ASCENT_MAX_SLOPE_DEG:
            raise ValueError(
                f"slope_deg must be in (0, {ASCENT_MAX_SLOPE_DEG:g}), got {self.slope_deg}"
            )
        if self.rough_field is not None:
            if self.terrain != "rough":
                raise ValueError(f'rough_field needs terrain = "rough", got {self.terrain!r}')
            check_rough_field(*self.rough_field)
        if self.perturb:
            from sim.physics.perturb import Perturbation

            Perturbation.from_pairs(self.perturb)  # names and scales

    @classmethod
    def from_toml(cls, doc: Mapping[str, Any], source: str = "") -> WorldSpec:
        """From a config's world keys (``WORLD_KEYS``; ``rough_field`` and ``perturb`` as
        tables). Raises ``onboard.schema.ConfigError`` naming the key."""
        prefix = f"{source}: " if source else ""
        w = convert(dict(doc), _WorldToml, source)
        rough_field = None
        if w.rough_field:
            if set(w.rough_field) != set(ROUGH_FIELD_KEYS):
                raise ConfigError(
                    f"{prefix}rough_field needs exactly the keys {list(ROUGH_FIELD_KEYS)}, "
                    f"got {sorted(w.rough_field)}"
                )
            spacing, corr, fine = (float(w.rough_field[k]) for k in ROUGH_FIELD_KEYS)
            rough_field = (spacing, corr, fine)
        pairs = tuple((str(n), float(x)) for n, x in sorted(w.perturb.items()))
        try:
            return cls(
                system=w.system, terrain=w.terrain, terrain_seed=w.terrain_seed,
                slope_deg=w.slope_deg, rough_slope_deg=w.rough_slope_deg,
                rough_field=rough_field, perturb=pairs,
            )  # fmt: skip
        except ValueError as err:
            raise ConfigError(f"{prefix}{err}") from None

    def ground(self) -> Any:
        """The terrain (``sim.physics.terrain.Terrain``) every episode of this world runs on."""
        from sim.physics import terrain as terrains

        return terrains.make(
            self.terrain, self.terrain_seed, self.slope_deg, self.rough_slope_deg, self.rough_field
        )

    def build(self) -> Any:
        import numpy as np

        from sim.physics.episode import Episode
        from sim.physics.params import SimConfig, system
        from sim.physics.perturb import Perturbation
        from sim.physics.sensors import mount_errors

        mount = None
        if self.imu_mount_seed is not None:
            rng = np.random.default_rng(self.imu_mount_seed)
            mount = mount_errors(rng, self.imu_clocking_deg, self.imu_tilt_deg)
        return Episode(
            SimConfig(system=system(self.system)),
            self.ground(),
            mount_error=mount,
            perturb=Perturbation.from_pairs(self.perturb) if self.perturb else None,
        )
