"""The robot's intrinsic state as the shared code sees it (paper Sec. 3.2)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.robot.topology import N_BARS, N_CABLES, N_NODES, FloatArray


@dataclass(frozen=True, eq=False)
class RobotState:
    """One instant of the robot, in one frame.

    Attributes:
        node_pos_m: ``[12, 3]`` node positions.
        node_vel_m_s: ``[12, 3]`` node velocities.
        bar_omega_rad_s: ``[6, 3]`` bar angular velocities (pseudo-vectors).
        rest_length_m: ``[24]`` cable rest lengths.
    """

    node_pos_m: FloatArray
    node_vel_m_s: FloatArray
    bar_omega_rad_s: FloatArray
    rest_length_m: FloatArray

    def __post_init__(self) -> None:
        shapes = {
            "node_pos_m": (N_NODES, 3),
            "node_vel_m_s": (N_NODES, 3),
            "bar_omega_rad_s": (N_BARS, 3),
            "rest_length_m": (N_CABLES,),
        }
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"RobotState.{name} must have shape {shape}, got {value.shape}")
            object.__setattr__(self, name, value)

    def as_vector(self) -> FloatArray:
        """All fields flattened in declaration order, ``[114]``."""
        return np.concatenate(
            [
                self.node_pos_m.ravel(),
                self.node_vel_m_s.ravel(),
                self.bar_omega_rad_s.ravel(),
                self.rest_length_m,
            ]
        )
