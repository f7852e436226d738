"""Orientation quantities of a (deformed) state: bottom triangle, heading, track (paper Sec. 3.3).

World frame: z up. All functions take node positions ``q`` as ``[12, 3]`` metres (any unit works,
the results are unit-free) and are pure.
"""

from __future__ import annotations

import math

import numpy as np

from onboard.robot.topology import DELTA, FloatArray, topology

_AREA_EPS = 1e-12


def centre_of_mass(q: FloatArray) -> FloatArray:
    """CoM of the structure, ``[3]``.

    Every bar carries the same mass symmetrically about its midpoint (motor blocks at both ends), so
    the CoM is the mean of the 12 nodes.
    """
    return np.asarray(q, dtype=np.float64).mean(axis=0)


def signed_volume(q: FloatArray) -> float:
    """Signed volume enclosed by the 20 faces in their alpha-beta-gamma order, ``q`` ``[12, 3]``.

    Positive for a state whose handedness matches the topology (outward normals), negative for its
    mirror image (e.g. after an improper relabeling). Far from zero for any state within the
    actuation bounds, so its sign is a robust handedness test.
    """
    f = topology().faces
    a, b, c = q[f[:, 0]], q[f[:, 1]], q[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def bottom_face(q: FloatArray, com: FloatArray | None = None) -> int:
    """The face mu lying directly below the CoM (paper Sec. 3.3), robust to strong deformation.

    The vertical line through the CoM is intersected with every face's ground projection (node
    order and normal signs play no part, so mirrored states work too). Of the faces it crosses, the
    lowest crossing is taken: on a non-convex deformed surface the line may cross several faces and
    the lowest is the one on the outside. If the line crosses none (a degenerate projection), the
    face whose projection comes closest to containing the CoM (largest minimum barycentric
    coordinate) is taken. Exact ties go to the lower face index.
    """
    q = np.asarray(q, dtype=np.float64)
    c = centre_of_mass(q) if com is None else np.asarray(com, dtype=np.float64)
    f = topology().faces
    a, b, g = q[f[:, 0]], q[f[:, 1]], q[f[:, 2]]
    e1, e2, r = (b - a)[:, :2], (g - a)[:, :2], (c[:2] - a[:, :2])
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ok = np.abs(det) > _AREA_EPS
    safe = np.where(ok, det, 1.0)
    w1 = (r[:, 0] * e2[:, 1] - r[:, 1] * e2[:, 0]) / safe
    w2 = (e1[:, 0] * r[:, 1] - e1[:, 1] * r[:, 0]) / safe
    w0 = 1.0 - w1 - w2
    wmin = np.where(ok, np.minimum(w0, np.minimum(w1, w2)), -np.inf)
    inside = wmin >= 0.0
    if inside.any():
        z = w0 * a[:, 2] + w1 * b[:, 2] + w2 * g[:, 2]
        z = np.where(inside, z, np.inf)
        return int(np.argmin(z))
    return int(np.argmax(wmin))


def horizontal_angle(v: FloatArray) -> float:
    """Angle of the ground-plane projection of ``v`` (``[2]`` or ``[3]``) from +x toward +y, rad."""
    return float(np.arctan2(v[1], v[0]))


def median_vector(q: FloatArray, alpha: int, beta: int, gamma: int) -> FloatArray:
    """(q_beta + q_gamma)/2 - q_alpha, the paper's raw heading vector, ``[3]``."""
    return 0.5 * (q[beta] + q[gamma]) - q[alpha]


def face_heading_angle(q: FloatArray, face_nodes: tuple[int, int, int], face_type: int) -> float:
    """Heading angle psi of a bottom face with nodes (alpha, beta, gamma) as in Fig. 3, rad.

    Delta: along the median from alpha. Lambda: the same rotated by +90 degrees about +z.
    (For Delta faces the selection function uses the three-fold symmetrised version in
    ``onboard.robot.remap``, which equals this on an undeformed face.)
    """
    psi = horizontal_angle(median_vector(q, *face_nodes))
    return psi if face_type == DELTA else psi + 0.5 * np.pi


def track_angle(direction: FloatArray, heading_rad: float) -> float:
    """Track nu of a world direction relative to a heading, wrapped to (-pi, pi], rad."""
    return wrap_angle(horizontal_angle(direction) - heading_rad)


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    w = float(np.mod(a + np.pi, 2.0 * np.pi) - np.pi)
    return np.pi if w == -np.pi else w


def rot_z(angle_rad: float) -> FloatArray:
    """``[3, 3]`` rotation about +z."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


LATERAL_REFLECTION = np.diag([1.0, -1.0, 1.0])


def random_rotation(rng: np.random.Generator) -> FloatArray:
    """A uniformly distributed random rotation matrix ``[3, 3]`` (QR of a Gaussian, sign-fixed)."""
    m = rng.normal(size=(3, 3))
    qm, r = np.linalg.qr(m)
    qm = qm * np.sign(np.diag(r))
    if np.linalg.det(qm) < 0:
        qm[:, 0] = -qm[:, 0]
    return qm


def rotvecs_to_matrices(rv: np.ndarray) -> np.ndarray:
    """Rotation vectors ``[n, 3]`` -> ``[n, 3, 3]`` (vectorised Rodrigues)."""
    th = np.linalg.norm(rv, axis=1)
    safe = np.where(th > 1e-12, th, 1.0)
    k = rv / safe[:, None]
    kx = np.zeros((len(rv), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx -= kx.transpose(0, 2, 1)
    s, c = np.sin(th)[:, None, None], (1.0 - np.cos(th))[:, None, None]
    return np.eye(3) + s * kx + c * (kx @ kx)


def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    """``[3, 3]`` rotation -> rotation vector ``[3]`` (log map, robust near pi)."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    if angle > math.pi - 1e-6:
        # axis from the symmetric part: R = 2 a a^T - I
        m = (r + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(m)))
        axis = m[:, k] / math.sqrt(max(m[k, k], 1e-300))
        return axis / np.linalg.norm(axis) * angle
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w / (2.0 * math.sin(angle)) * angle
