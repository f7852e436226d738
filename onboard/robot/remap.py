"""Selection function j(x) and the remapping H = A L (paper Sec. 4, Eqs. 3-5, 9-10, 14).

A ``Remap`` is one candidate H_j for the current bottom face mu: the relabeling ``j`` that sends mu
onto the reference face (Delta_R or Lambda_R) and the world-to-vehicle transform ``A``. ``A`` is a
rotation about the vertical that puts the heading h on +x, preceded by the lateral reflection
``diag(1, -1, 1)`` exactly when the relabeled state has the opposite handedness (negative signed
volume), i.e. det A = det M_j for a state of positive handedness. The vehicle frame is: x forward
(h), y left, z up.

Headings (see ``docs/symmetry.md``):
* Lambda: the median from alpha rotated +90 degrees, as in the paper. The two candidates differ by
  an improper relabeling, and the reduced track is always within +-90 degrees.
* Delta: the paper uses the median from alpha. On a strongly deformed face the three medians are not
  120 degrees apart and the +-60 degree bound of Sec. 4.3 can fail, so each candidate's heading is
  the three-fold symmetrised median direction (the circular mean of the three medians, each rotated
  into the candidate's role). This equals the paper's heading on an undeformed face and keeps the
  three candidates exactly 120 degrees apart, so the reduced track is always within +-60 degrees.

The selection (Eq. 10) minimises the absolute reduced track of the commanded direction of motion
(the waypoint direction g): that direction is what both training and the robot know.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from onboard.robot.orientation import (
    LATERAL_REFLECTION,
    bottom_face,
    centre_of_mass,
    horizontal_angle,
    median_vector,
    rot_z,
    signed_volume,
)
from onboard.robot.state import RobotState
from onboard.robot.symmetry import symmetry_group
from onboard.robot.topology import DELTA, FloatArray, reference_face, topology

_THIRD = 2.0 * np.pi / 3.0
_REFLECT_ROW = np.diag(LATERAL_REFLECTION)  # [1, -1, 1]: x @ S == x * this, M @ S == M * this


@dataclass(frozen=True, eq=False)
class Remap:
    """One remapping H_j = A L_j.

    Attributes:
        j: relabeling index into ``symmetry_group()``.
        face: the bottom face mu (original labels).
        face_type: DELTA or LAMBDA.
        reflect: whether ``A`` contains the lateral reflection.
        heading_rad: heading psi, measured in the (reflected, if ``reflect``) world frame.
        A: ``[3, 3]`` world -> vehicle frame, orthogonal, det -1 when ``reflect``.
    """

    j: int
    face: int
    face_type: int
    reflect: bool
    heading_rad: float
    A: FloatArray

    @property
    def det(self) -> float:
        return -1.0 if self.reflect else 1.0

    def track(self, direction: FloatArray) -> float:
        """Reduced track nu of a world ground-plane direction, rad in (-pi, pi]."""
        return horizontal_angle(self.reduce_direction(direction))

    def reduce_direction(self, direction: FloatArray) -> FloatArray:
        """A world direction (``[2]`` or ``[3]``, vertical ignored) in the vehicle frame, ``[2]``."""
        d = np.array([direction[0], direction[1], 0.0])
        return (self.A @ d)[:2]


def candidates(q: FloatArray, face: int | None = None) -> tuple[Remap, ...]:
    """All remappings J_mu (Eq. 9) for the bottom face of node positions ``q`` ``[12, 3]``.

    ``face`` overrides the detected bottom face (used by NeighborTri duplication and on the robot,
    where mu comes from the debounced classifier). Returns 3 candidates on Delta, 2 on Lambda, in
    increasing ``j``.
    """
    g = symmetry_group()
    q = np.asarray(q, dtype=np.float64)
    mu = bottom_face(q) if face is None else int(face)
    ftype, js, roles = _face_candidates(mu)
    handed = signed_volume(q) >= 0.0
    out = []
    delta_base: dict[bool, float] = {}  # symmetrised heading of roles[0], per reflection state
    for j, (a, b, c) in zip(js, roles, strict=True):
        reflect = handed != bool(g.proper[j])
        qs = q * _REFLECT_ROW if reflect else q  # the lateral reflection, row-wise
        if ftype == DELTA:
            base = roles[0]
            m = base.index(a)
            # Symmetrised median direction (docs/symmetry.md): candidate with alpha = base[m] is
            # the candidate with alpha = base[0] turned by -120 deg * m.
            if reflect not in delta_base:
                z = sum(
                    np.exp(1j * (horizontal_angle(median_vector(qs, *_rot(base, n))) + _THIRD * n))
                    for n in range(3)
                )
                delta_base[reflect] = float(np.angle(z))
            psi = delta_base[reflect] - _THIRD * m
        else:
            psi = horizontal_angle(median_vector(qs, a, b, c)) + 0.5 * np.pi
        A = rot_z(-psi) * _REFLECT_ROW if reflect else rot_z(-psi)
        out.append(Remap(j=j, face=mu, face_type=ftype, reflect=reflect, heading_rad=psi, A=A))
    return tuple(out)


@cache
def _face_candidates(mu: int) -> tuple[int, list[int], list[tuple[int, int, int]]]:
    """(face type, the j with L_j(mu) = reference face, their alpha/beta/gamma roles)."""
    g = symmetry_group()
    topo = topology()
    ftype = int(topo.face_type[mu])
    ref = reference_face(ftype)
    js = [j for j in range(len(g.matrices)) if g.face_perm[j, ref] == mu]
    roles: list[tuple[int, int, int]] = []
    for j in js:
        a, b, c = (int(g.node_perm[j][n]) for n in topo.faces[ref])
        roles.append((a, b, c))
    return ftype, js, roles


def _rot(t: tuple[int, int, int], n: int) -> tuple[int, int, int]:
    return (t[n % 3], t[(n + 1) % 3], t[(n + 2) % 3])


def select(q: FloatArray, direction: FloatArray, face: int | None = None) -> Remap:
    """The selection function j(x) (Eqs. 9-10): the candidate with the smallest |reduced track|.

    Args:
        q: ``[12, 3]`` node positions.
        direction: commanded ground-plane direction of motion, ``[2]`` or ``[3]`` (need not be unit).
        face: bottom face override (see ``candidates``).
    """
    return select_among(candidates(q, face), direction)


def select_among(opts: tuple[Remap, ...], direction: FloatArray) -> Remap:
    """Eq. 10 over given candidates: the one with the smallest |reduced track| (first on ties)."""
    return min(opts, key=lambda o: abs(o.track(direction)))


def same_tri(q: FloatArray, chosen: Remap) -> tuple[Remap, ...]:
    """SameTri duplication frames (Sec. 5.3): J_mu without the selected j."""
    return tuple(o for o in candidates(q, chosen.face) if o.j != chosen.j)


def neighbor_face(q: FloatArray, face: int) -> int:
    """The neighbour of ``face`` whose centre is closest to the CoM in the ground plane."""
    topo = topology()
    q = np.asarray(q, dtype=np.float64)
    com = centre_of_mass(q)
    nbrs = topo.face_neighbors[face]
    centres = q[topo.faces[nbrs]].mean(axis=1)
    d = np.linalg.norm(centres[:, :2] - com[:2], axis=1)
    return int(nbrs[int(np.argmin(d))])


def neighbor_tri(q: FloatArray, chosen: Remap) -> tuple[Remap, ...]:
    """NeighborTri duplication frames (Sec. 5.3): J_mu' for the nearest neighbouring face mu'."""
    return candidates(q, neighbor_face(q, chosen.face))


# --- applying H and its inverse -------------------------------------------------------------


def reduce_positions(q: FloatArray, h: Remap, com: FloatArray | None = None) -> FloatArray:
    """CoM-relative node positions in the reduced frame: ``A (q[L] - com)``, ``[12, 3]``."""
    c = centre_of_mass(q) if com is None else com
    p = symmetry_group().node_perm[h.j]
    return (np.asarray(q)[p] - c) @ h.A.T


def reduce_node_vectors(v: FloatArray, h: Remap) -> FloatArray:
    """Per-node vectors (velocities) in the reduced frame, ``[12, 3]``."""
    return np.asarray(v)[symmetry_group().node_perm[h.j]] @ h.A.T


def reduce_bar_pseudovectors(w: FloatArray, h: Remap) -> FloatArray:
    """Per-bar pseudo-vectors (angular velocities): ``det(A) A w[L]``, ``[6, 3]``.

    A bar's angular velocity does not depend on which end is first, so bar flips play no part.
    """
    return h.det * (np.asarray(w)[symmetry_group().bar_perm[h.j]] @ h.A.T)


def reduce_cables(x: NDArray[Any], h: Remap) -> NDArray[Any]:
    """Per-cable scalars (rest lengths, tensions) in reduced order, ``[..., 24]``."""
    return np.asarray(x)[..., symmetry_group().cable_perm[h.j]]


def restore_cables(x_reduced: NDArray[Any], h: Remap) -> NDArray[Any]:
    """Inverse of ``reduce_cables``: reduced cable order back to physical order, ``[..., 24]``."""
    x_reduced = np.asarray(x_reduced)
    out = np.empty_like(x_reduced)
    out[..., symmetry_group().cable_perm[h.j]] = x_reduced
    return out


def reduce_state(s: RobotState, h: Remap) -> RobotState:
    """H applied to every state quantity (Eq. 5); positions become CoM-relative."""
    return RobotState(
        node_pos_m=reduce_positions(s.node_pos_m, h),
        node_vel_m_s=reduce_node_vectors(s.node_vel_m_s, h),
        bar_omega_rad_s=reduce_bar_pseudovectors(s.bar_omega_rad_s, h),
        rest_length_m=reduce_cables(s.rest_length_m, h),
    )


def restore_state(r: RobotState, h: Remap, com: FloatArray) -> RobotState:
    """H^-1: a reduced state back to the world frame and physical labels, CoM placed at ``com``."""
    g = symmetry_group()
    inv_nodes = np.argsort(g.node_perm[h.j])
    inv_bars = np.argsort(g.bar_perm[h.j])
    A = h.A  # orthogonal: A^-1 = A^T, so x_world = x_reduced @ A
    return RobotState(
        node_pos_m=(r.node_pos_m @ A + com)[inv_nodes],
        node_vel_m_s=(r.node_vel_m_s @ A)[inv_nodes],
        bar_omega_rad_s=(h.det * (r.bar_omega_rad_s @ A))[inv_bars],
        rest_length_m=restore_cables(r.rest_length_m, h),
    )
