"""Observation and action layout of the policy, version 1 (paper Sec. 6.3; ``docs/layout.md``).

This is the one function that training, evaluation and the robot call to build the policy input,
and the one that maps the policy output back to the 24 physical cables.

Observation ``y`` (float32, 45 values, reduced frame and reduced labels):

====== ===== ================================================================
index  count meaning
====== ===== ================================================================
0      1     bottom triangle type: 1.0 for Delta, 0.0 for Lambda
1-24   24    reduced cable rest lengths, in units of bar length b
25-42  18    reduced bar angular velocities, rad/s, bar-major (x, y, z per bar)
43-44  2     reduced direction to the active waypoint: cos nu, sin nu
====== ===== ================================================================

Versions 2 and 3 (training and simulation only; the onboard service runs version 1 and refuses
any other) append values to version 1 (``extra_inputs``):

======= ===== ================================================================
version index meaning
======= ===== ================================================================
2       45-46 support tilt: the bottom triangle's upward unit normal in the vehicle frame, x and y
3       45-47 privileged, a diagnostic: the CoM velocity, m/s, in the vehicle frame
3       48-56 privileged: the bottom triangle's nodes, CoM-relative, m, reduced labels and frame
======= ===== ================================================================

Version 3 is the C-step's own state (the ``bottom3`` x-breve): no robot measures it; it asks
whether the policy could learn if it saw what the C-step sees.

Action ``u`` (24 values): reduced rest-length targets in units of b. ``action_to_rest_lengths``
applies H^-1 (relabel back to physical cables), scales by b and clips to the bounds.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from onboard.constants import REST_MAX_B, REST_MIN_B
from onboard.robot.remap import (
    Remap,
    reduce_bar_pseudovectors,
    reduce_cables,
    reduce_positions,
    restore_cables,
)
from onboard.robot.topology import DELTA, N_BARS, N_CABLES, FloatArray, reference_face, topology

LAYOUT_VERSION = 1  # the layout the onboard service runs
OBS_DIM = 1 + N_CABLES + 3 * N_BARS + 2
OBS_DIMS = {1: OBS_DIM, 2: OBS_DIM + 2, 3: OBS_DIM + 12}  # layout version -> observation size
ACT_DIM = N_CABLES
OBS_SLICES = {
    "triangle_type": slice(0, 1),
    "rest_length_b": slice(1, 1 + N_CABLES),
    "bar_omega_rad_s": slice(1 + N_CABLES, 1 + N_CABLES + 3 * N_BARS),
    "waypoint_dir": slice(OBS_DIM - 2, OBS_DIM),
}
EXTRA_SLICES = {  # what versions 2 and 3 append
    2: {"support_tilt": slice(OBS_DIM, OBS_DIM + 2)},
    3: {
        "com_vel_m_s": slice(OBS_DIM, OBS_DIM + 3),
        "bottom_nodes_m": slice(OBS_DIM + 3, OBS_DIM + 12),
    },
}


def layout_of(obs_dim: int) -> int:
    """The layout version of a policy from its input size (45: 1, 47: 2, 57: 3); ValueError
    otherwise."""
    for version, dim in OBS_DIMS.items():
        if dim == obs_dim:
            return version
    raise ValueError(f"a policy input of {obs_dim} values is no observation layout ({OBS_DIMS})")


def support_tilt(h: Remap, node_pos_m: FloatArray) -> FloatArray:
    """Layout version 2's extra input: the upward unit normal of the bottom face ``h.face`` in
    the vehicle frame, its x and y, ``[2]`` (0 on level ground; it points where the support
    falls away). A polar vector, so ``A`` applies as it is (its reflection included)."""
    q = np.asarray(node_pos_m, dtype=np.float64)[list(topology().faces[h.face])]
    return (h.A @ upward_normals(q))[:2]


def privileged_state(h: Remap, node_pos_m: FloatArray, node_vel_m_s: FloatArray) -> FloatArray:
    """Layout version 3's extra inputs, ``[12]``: the CoM velocity (m/s) and the bottom face's
    three nodes CoM-relative (m), in the vehicle frame and reduced labels (the C-step's
    ``bottom3`` state, ``toolchain.gps.reduce``). Simulator only: a diagnostic."""
    nodes = list(topology().faces[reference_face(h.face_type)])
    com_vel = h.A @ np.asarray(node_vel_m_s, dtype=np.float64).mean(axis=0)
    return np.concatenate([com_vel, reduce_positions(node_pos_m, h)[nodes].ravel()])


def extra_inputs(
    layout: int, h: Remap, node_pos_m: FloatArray, node_vel_m_s: FloatArray
) -> FloatArray | None:
    """What ``layout`` appends to version 1 for the true state in frame ``h`` (None: version 1)."""
    if layout == 1:
        return None
    if layout == 2:
        return support_tilt(h, node_pos_m)
    if layout == 3:
        return privileged_state(h, node_pos_m, node_vel_m_s)
    raise ValueError(f"observation layout {layout} is none of {sorted(OBS_DIMS)}")


def upward_normals(tri: FloatArray) -> FloatArray:
    """Unit normals, pointing up (z >= 0), of triangles ``[..., 3, 3]`` (three corners each)."""
    p = np.asarray(tri, dtype=np.float64)
    n = np.cross(p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :])
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return np.where(n[..., 2:3] < 0.0, -n, n)


def build_observation(
    h: Remap,
    rest_length_m: FloatArray,
    bar_omega_rad_s: FloatArray,
    goal_dir: FloatArray,
    bar_length_m: float,
    extra: FloatArray | None = None,
) -> np.ndarray:
    """The policy input y for one instant, ``[45]`` float32 (with ``extra``, ``extra_inputs``'
    values for layout 2 or 3, appended: ``[47]`` or ``[57]``).

    Args:
        h: the selected remapping (``onboard.robot.remap.select``, or the robot's estimate).
        rest_length_m: ``[24]`` physical cable rest lengths, m.
        bar_omega_rad_s: ``[6, 3]`` bar angular velocities in the frame ``h.A`` maps from.
        goal_dir: ``[2]`` or ``[3]`` direction to the active waypoint in that same frame.
        bar_length_m: b.
    """
    more = np.zeros(0) if extra is None else np.asarray(extra, dtype=np.float64).ravel()
    y = np.empty(OBS_DIM + len(more), dtype=np.float32)
    y[0] = 1.0 if h.face_type == DELTA else 0.0
    y[OBS_SLICES["rest_length_b"]] = reduce_cables(rest_length_m, h) / bar_length_m
    y[OBS_SLICES["bar_omega_rad_s"]] = reduce_bar_pseudovectors(bar_omega_rad_s, h).ravel()
    d = h.reduce_direction(goal_dir)
    n = float(np.hypot(d[0], d[1]))
    y[OBS_SLICES["waypoint_dir"]] = d / n if n > 0.0 else (1.0, 0.0)
    y[OBS_DIM:] = more
    return y


def rest_lengths_to_action(rest_length_m: FloatArray, h: Remap, bar_length_m: float) -> FloatArray:
    """Physical rest-length targets, m ``[24]`` -> reduced action in units of b ``[24]``."""
    return reduce_cables(np.asarray(rest_length_m, dtype=np.float64) / bar_length_m, h)


def action_to_rest_lengths(
    u: FloatArray,
    h: Remap,
    bar_length_m: float,
    bounds_b: tuple[float, float] = (REST_MIN_B, REST_MAX_B),
) -> FloatArray:
    """Reduced action (units of b) ``[24]`` -> physical rest-length targets, m, clipped to
    ``bounds_b`` (units of b; default the robot's physical range). Training, evaluation and the
    robot (``onboard.control``, with the service's configured bounds) all go through it."""
    u = np.clip(np.asarray(u, dtype=np.float64), *bounds_b)
    return restore_cables(u, h) * bar_length_m


def act(
    policy: Callable[[np.ndarray], np.ndarray],
    h: Remap,
    rest_length_m: FloatArray,
    bar_omega_rad_s: FloatArray,
    goal_dir: FloatArray,
    bar_length_m: float,
    extra: FloatArray | None = None,
) -> tuple[np.ndarray, np.ndarray, FloatArray]:
    """One step of a reduced policy ``y -> u`` in frame ``h`` on a known state: the observation
    ``[45]`` (with ``extra`` appended: layouts 2 and 3), the reduced action ``[24]`` (units of b) and the physical
    targets, m ``[24]`` (the toolchain's controllers, and ``sim.render``, on the simulator's true
    state)."""
    y = build_observation(h, rest_length_m, bar_omega_rad_s, goal_dir, bar_length_m, extra)
    u = np.asarray(policy(y), dtype=np.float64).reshape(ACT_DIM)
    return y, u, action_to_rest_lengths(u, h, bar_length_m)
