"""Random deformed robot states for property tests (generic: no exact ties)."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from onboard.robot import RobotState, neutral_nodes, topology
from onboard.robot.orientation import random_rotation

B = 1.94


def deformed_nodes(rng: np.random.Generator, amplitude_b: float, b: float = B) -> np.ndarray:
    """Neutral shape with every node displaced by up to ``amplitude_b * b``, bars kept rigid,
    then a uniformly random orientation and a random position. ``[12, 3]``."""
    q = neutral_nodes(b) + rng.uniform(-amplitude_b, amplitude_b, size=(12, 3)) * b
    for i, j in topology().bars:
        mid, axis = 0.5 * (q[i] + q[j]), q[j] - q[i]
        axis = axis / np.linalg.norm(axis)
        q[i], q[j] = mid - 0.5 * b * axis, mid + 0.5 * b * axis
    q = q @ random_rotation(rng).T
    return q + np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(0, 2)])


def random_state(rng: np.random.Generator, amplitude_b: float) -> RobotState:
    return RobotState(
        node_pos_m=deformed_nodes(rng, amplitude_b),
        node_vel_m_s=rng.normal(scale=0.5, size=(12, 3)),
        bar_omega_rad_s=rng.normal(scale=1.0, size=(6, 3)),
        rest_length_m=rng.uniform(0.25, 0.75, size=24) * B,
    )


def random_direction(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(-np.pi, np.pi)
    return np.array([np.cos(a), np.sin(a)]) * rng.uniform(0.1, 10.0)


@st.composite
def states_and_directions(draw: st.DrawFn, max_amplitude_b: float = 0.2):
    """(state, direction, rng) with a generic deformation of up to ``max_amplitude_b``."""
    seed = draw(st.integers(min_value=0, max_value=2**63 - 1))
    amplitude = draw(st.floats(min_value=0.01, max_value=max_amplitude_b))
    rng = np.random.default_rng(seed)
    return random_state(rng, amplitude), random_direction(rng), rng
