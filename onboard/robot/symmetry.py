"""The 24 relabelings L_j of the structure (paper Sec. 4.3).

They are the automorphisms of the bar/cable graph. Each is realised on the neutral shape by an
orthogonal matrix M_j of the pyritohedral group T_h (cyclic coordinate permutations times sign
flips): 12 proper rotations and 12 improper operations.

Convention: relabeling by j sends a state with node positions ``q`` to ``q[node_perm[j]]``, i.e.
the relabeled node ``i`` is the original node ``node_perm[j][i]``. Likewise for bars
(``bar_perm``) and cables (``cable_perm``). On the neutral shape ``q0[node_perm[j]] == q0 @ M_j.T``.
Composition: relabeling by ``j`` then ``k`` equals relabeling by ``compose(j, k)``, whose node
permutation is ``node_perm[j][node_perm[k]]`` and whose matrix is ``M_j @ M_k``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache

import numpy as np

from onboard.robot.topology import (
    N_BARS,
    N_CABLES,
    N_FACES,
    N_NODES,
    FloatArray,
    IntArray,
    neutral_nodes,
    topology,
)

N_SYM = 24


@dataclass(frozen=True, eq=False)
class SymmetryGroup:
    """All 24 relabelings as stacked tables (read-only arrays).

    Attributes:
        matrices: ``[24, 3, 3]`` orthogonal M_j.
        proper: ``[24]`` True where det M_j = +1.
        node_perm: ``[24, 12]``; relabeled node i is original node ``node_perm[j, i]``.
        bar_perm: ``[24, 6]``; relabeled bar k is original bar ``bar_perm[j, k]``.
        bar_flip: ``[24, 6]`` True where the relabeled bar's first node is the original's second.
        cable_perm: ``[24, 24]``; relabeled cable c is original cable ``cable_perm[j, c]``.
        face_perm: ``[24, 20]``; relabeled face f is original face ``face_perm[j, f]``
            (as node sets).
        compose_table: ``[24, 24]``; ``compose_table[j, k]`` = relabel by j then by k.
        inverse: ``[24]``.
        identity: index of the identity.
    """

    matrices: FloatArray
    proper: np.ndarray
    node_perm: IntArray
    bar_perm: IntArray
    bar_flip: np.ndarray
    cable_perm: IntArray
    face_perm: IntArray
    compose_table: IntArray
    inverse: IntArray
    identity: int

    def compose(self, j: int, k: int) -> int:
        return int(self.compose_table[j, k])


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _th_matrices() -> list[FloatArray]:
    """The 24 matrices of T_h: even (cyclic) coordinate permutations times sign diagonals."""
    mats = []
    eye = np.eye(3)
    for shift in range(3):
        perm = eye[[(i + shift) % 3 for i in range(3)]]
        for signs in itertools.product((1.0, -1.0), repeat=3):
            mats.append(np.diag(signs) @ perm)
    return mats


@cache
def symmetry_group() -> SymmetryGroup:
    """The group, computed once from the neutral shape (deterministic order, identity first)."""
    topo = topology()
    q0 = neutral_nodes(1.0)
    mats = _th_matrices()
    node_perm = np.zeros((N_SYM, N_NODES), dtype=np.int64)
    for j, m in enumerate(mats):
        image = q0 @ m.T  # M_j applied to every neutral node
        dist = np.linalg.norm(image[:, None, :] - q0[None, :, :], axis=-1)
        node_perm[j] = np.argmin(dist, axis=1)
        if not np.allclose(dist[np.arange(N_NODES), node_perm[j]], 0.0, atol=1e-12):
            raise AssertionError(f"T_h element {j} does not map the neutral shape onto itself")

    bar_perm = np.zeros((N_SYM, N_BARS), dtype=np.int64)
    bar_flip = np.zeros((N_SYM, N_BARS), dtype=bool)
    cable_perm = np.zeros((N_SYM, N_CABLES), dtype=np.int64)
    face_perm = np.zeros((N_SYM, N_FACES), dtype=np.int64)
    cable_of = {frozenset(map(int, c)): i for i, c in enumerate(topo.cables)}
    face_of = {frozenset(map(int, f)): i for i, f in enumerate(topo.faces)}
    for j in range(N_SYM):
        p = node_perm[j]
        for k, (a, b) in enumerate(topo.bars):
            pa, pb = int(p[a]), int(p[b])
            bar_perm[j, k] = topo.node_bar[pa]
            if topo.node_bar[pb] != bar_perm[j, k]:
                raise AssertionError("relabeling does not map bars to bars")
            bar_flip[j, k] = pa % 2 == 1
        for c, (a, b) in enumerate(topo.cables):
            cable_perm[j, c] = cable_of[frozenset((int(p[a]), int(p[b])))]
        for f, nodes in enumerate(topo.faces):
            face_perm[j, f] = face_of[frozenset(int(p[n]) for n in nodes)]

    key = {tuple(node_perm[j]): j for j in range(N_SYM)}
    compose_table = np.array(
        [[key[tuple(node_perm[j][node_perm[k]])] for k in range(N_SYM)] for j in range(N_SYM)]
    )
    identity = key[tuple(range(N_NODES))]
    inverse = np.array([int(np.flatnonzero(compose_table[j] == identity)[0]) for j in range(N_SYM)])
    matrices = np.stack(mats)
    return SymmetryGroup(
        matrices=_ro(matrices),
        proper=_ro(np.linalg.det(matrices) > 0),
        node_perm=_ro(node_perm),
        bar_perm=_ro(bar_perm),
        bar_flip=_ro(bar_flip),
        cable_perm=_ro(cable_perm),
        face_perm=_ro(face_perm),
        compose_table=_ro(compose_table),
        inverse=_ro(inverse),
        identity=identity,
    )
