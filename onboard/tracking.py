"""Orientation without position (paper Sec. 8.1): bottom-triangle debouncing and heading tracking.

The robot cannot see its yaw. It keeps the commanded direction fixed in its own body frame (the
neutral shape's coordinates) and, each time the debounced bottom triangle changes from mu to mu',
turns that direction by the rigid rotation of the neutral shape that takes mu's outward normal to
mu''s: across a shared edge this is the roll about that edge. Deformation and slip make it drift;
the drift is what the hardware-in-the-loop run reports.

The "estimated world frame" for a bottom face mu is the neutral shape turned so that mu faces
straight down (z up) with mu's heading h along +x; selection, remapping and the observation are
computed in it exactly as in simulation.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from onboard.robot.orientation import median_vector
from onboard.robot.topology import DELTA, neutral_nodes, topology


class Debouncer:
    """Accept a new bottom triangle only after ``k`` identical consecutive answers (Sec. 8.1)."""

    def __init__(self, k: int = 3) -> None:
        if k < 1:
            raise ValueError("debounce count must be >= 1")
        self.k = k
        self.candidate: int | None = None
        self.count = 0
        self.accepted: int | None = None

    def update(self, face: int) -> int | None:
        if face == self.candidate:
            self.count += 1
        else:
            self.candidate, self.count = face, 1
        if self.count >= self.k:
            self.accepted = self.candidate
        return self.accepted

    def reset(self) -> None:
        self.candidate, self.count, self.accepted = None, 0, None


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The minimal rotation taking unit vector ``a`` to unit vector ``b``, ``[3, 3]``."""
    v = np.cross(a, b)
    c = float(a @ b)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = v / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


@cache
def face_frames(b: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(outward unit normals ``[20, 3]``, body-to-estimated-world rotations ``[20, 3, 3]``)."""
    topo = topology()
    q = neutral_nodes(b)
    normals = np.zeros((20, 3))
    frames = np.zeros((20, 3, 3))
    for f, (a, bb, c) in enumerate(topo.faces):
        n = np.cross(q[bb] - q[a], q[c] - q[bb])
        n /= np.linalg.norm(n)
        normals[f] = n
        h = median_vector(q, int(a), int(bb), int(c))
        if topo.face_type[f] != DELTA:
            h = np.cross(-n, h)  # +90 deg about "up" (= -n)
        z = -n
        x = h - (h @ z) * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        frames[f] = np.stack([x, y, z])  # rows: world axes in body coordinates
    return normals, frames


class HeadingTracker:
    """The commanded direction, kept in body coordinates and advanced over each face change."""

    def __init__(self, face: int, heading_rad: float) -> None:
        """``heading_rad``: commanded direction measured in ``face``'s frame (0 = its heading h)."""
        normals, frames = face_frames()
        self.face = face
        g_world = np.array([np.cos(heading_rad), np.sin(heading_rad), 0.0])
        self.goal_body = frames[face].T @ g_world
        self.crossings = 0

    def on_face(self, face: int) -> None:
        if face == self.face:
            return
        normals, _ = face_frames()
        r = _rotation_between(normals[self.face], normals[face])
        g = r @ self.goal_body
        n = normals[face]
        g = g - (g @ n) * n
        self.goal_body = g / np.linalg.norm(g)
        self.face = face
        self.crossings += 1

    def goal_world(self) -> np.ndarray:
        """The commanded direction in the current face's estimated world frame, ``[2]``."""
        _, frames = face_frames()
        return (frames[self.face] @ self.goal_body)[:2]


@cache
def estimated_nodes(face: int, b: float) -> np.ndarray:
    """Neutral node positions in ``face``'s estimated world frame, ``[12, 3]`` (read-only)."""
    _, frames = face_frames()
    q = neutral_nodes(b) @ frames[face].T
    q.setflags(write=False)
    return q


@cache
def _bar_axes(face: int) -> np.ndarray:
    q = estimated_nodes(face, 1.0)
    u = q[1::2] - q[0::2]
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    u.setflags(write=False)
    return u


@cache
def _world_triads(face: int) -> tuple[np.ndarray, np.ndarray]:
    """Per bar, the world side of TRIAD for ``face``: columns (axis, axis x e_z normalised, their
    cross product) ``[6, 3, 3]``, and whether axis x e_z is long enough to fix the roll ``[6]``."""
    u = _bar_axes(face)
    r2 = np.stack([u[:, 1], -u[:, 0], np.zeros(6)], axis=1)  # axis x e_z (world)
    nr = np.linalg.norm(r2, axis=1)
    r2 = r2 / np.where(nr > 1e-9, nr, 1.0)[:, None]
    world = np.stack([u, r2, np.cross(u, r2)], axis=2)
    world.setflags(write=False)
    ok = nr >= 0.2
    ok.setflags(write=False)
    return world, ok


def bar_rotations(face: int, up_body: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
    """Per-bar body-to-world rotations ``[6, 3, 3]`` in ``face``'s estimated world frame (TRIAD).

    Primary vector: the bar axis from the neutral shape; secondary: the measured "up" direction
    in the bar's frame, which fixes the bar's roll. Where up is nearly along the bar (roll not
    observable) the ``previous`` estimate, or a default roll, is kept.

    The body side is (e_z, t, e_z x t) with t = e_z x up normalised, so ``world @ body.T`` is
    written out by columns (this runs at 10 Hz on the robot).
    """
    world, ok_world = _world_triads(face)
    g = np.asarray(up_body, dtype=np.float64)
    nt = np.hypot(g[:, 0], g[:, 1])
    ok = ok_world & (nt >= 0.2)
    scale = np.where(ok, nt, 1.0)
    tx = np.where(ok, -g[:, 1] / scale, 0.0)[:, None]  # t = e_z x up / |..|, default e_y
    ty = np.where(ok, g[:, 0] / scale, 1.0)[:, None]
    out = np.empty((6, 3, 3))
    out[:, :, 0] = world[:, :, 1] * tx - world[:, :, 2] * ty
    out[:, :, 1] = world[:, :, 1] * ty + world[:, :, 2] * tx
    out[:, :, 2] = world[:, :, 0]
    if previous is not None:
        out[~ok] = previous[~ok]
    return out
