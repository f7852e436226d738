"""The world an episode runs in, as a picklable description (``WorldSpec``): the system, the
terrain and its field, the IMU mounting and the reality-gap perturbations. Every worker process
(``toolchain.pool``, ``toolchain.ray_backend``) builds the same Episode from it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sim.physics.terrain import ROUGH_MEAN_SLOPE_DEG


@dataclass(frozen=True)
class WorldSpec:
    """Enough to build the same Episode in every worker (picklable)."""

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
