"""Topology and neutral geometry of the 6-bar icosahedral tensegrity (paper Sec. 3.1, Fig. 2).

Everything here is derived once, deterministically, from the neutral shape, so the numbering
(documented in ``docs/numbering.md``) is fixed by the code:

* nodes: bar ``k`` joins nodes ``2k`` and ``2k+1``. Bars 0, 1 lie along x (at z = +-b/4), bars 2, 3
  along y (x = +-b/4), bars 4, 5 along z (y = +-b/4); the first node of each bar is at the negative end.
* cables: the 24 hull edges of length sqrt(6)/4 b, sorted by (lower node, higher node).
* virtual edges: the 6 hull edges of length b/2 between the ends of parallel bars.
* faces: the 20 hull triangles, sorted by their node sets; 8 closed (Delta, three cables) and 12 open
  (Lambda, two cables and one virtual edge). Each face is stored in the paper's order alpha, beta,
  gamma with outward normal (q_beta - q_alpha) x (q_gamma - q_beta); on Lambda, alpha is the node
  opposite the virtual edge; on Delta, alpha is the lowest node number.

World frame convention (used everywhere in this project): z is up, gravity along -z.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache

import numpy as np
from numpy.typing import NDArray

N_NODES = 12
N_BARS = 6
N_CABLES = 24
N_VIRTUAL = 6
N_FACES = 20

DELTA = 0
LAMBDA = 1

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def neutral_nodes(b: float = 1.0) -> FloatArray:
    """Node positions of the neutral shape (all cables equal), centred on the origin.

    Returns ``[12, 3]`` in the units of ``b``: nodes at (+-b/2, 0, +-b/4) and cyclic permutations.
    """
    h, q = 0.5 * b, 0.25 * b
    nodes = []
    for axis in range(3):  # bars along x, then y, then z
        off_axis = (axis + 2) % 3  # bars along x are offset in z, along y in x, along z in y
        for offset in (+q, -q):
            for end in (-h, +h):
                p = [0.0, 0.0, 0.0]
                p[axis] = end
                p[off_axis] = offset
                nodes.append(p)
    return np.asarray(nodes, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Topology:
    """Index tables of the structure. All arrays are read-only.

    Attributes:
        bars: ``[6, 2]`` node indices of each bar.
        cables: ``[24, 2]`` node indices of each cable (lower index first).
        virtual_edges: ``[6, 2]`` node indices of each virtual edge.
        faces: ``[20, 3]`` node indices in alpha, beta, gamma order.
        face_type: ``[20]`` DELTA (0) or LAMBDA (1).
        face_edges: ``[20, 3]`` edge ids of each face; an edge id is a cable index (0..23) or
            24 + virtual-edge index.
        face_neighbors: ``[20, 3]`` the face across each edge of ``face_edges``.
        node_bar: ``[12]`` bar of each node.
        node_cables: ``[12, 4]`` the four cables at each node.
        cable_module_node: ``[24]`` the end cap whose spool module drives each cable (two per node).
    """

    bars: IntArray
    cables: IntArray
    virtual_edges: IntArray
    faces: IntArray
    face_type: IntArray
    face_edges: IntArray
    face_neighbors: IntArray
    node_bar: IntArray
    node_cables: IntArray
    cable_module_node: IntArray

    @property
    def delta_faces(self) -> IntArray:
        return np.flatnonzero(self.face_type == DELTA)

    @property
    def lambda_faces(self) -> IntArray:
        return np.flatnonzero(self.face_type == LAMBDA)

    def cable_index(self, a: int, b: int) -> int:
        """Index of the cable joining nodes ``a`` and ``b``; ``KeyError`` if there is none."""
        return _cable_lookup(self)[(min(a, b), max(a, b))]


def _readonly(a: NDArray[np.int64]) -> IntArray:
    a = np.ascontiguousarray(a, dtype=np.int64)
    a.setflags(write=False)
    return a


def _module_assignment(cables: IntArray) -> IntArray:
    """Give each cable a driving node so that every node drives exactly two cables.

    The cable graph is 4-regular, so an Euler circuit exists; orienting each cable along the circuit
    gives every node out-degree 2. Hierholzer's algorithm from node 0, smallest neighbour first, so
    the result is deterministic.
    """
    adjacency: dict[int, list[tuple[int, int]]] = {n: [] for n in range(N_NODES)}
    for c, (a, b) in enumerate(cables):
        adjacency[int(a)].append((int(b), c))
        adjacency[int(b)].append((int(a), c))
    for n in adjacency:
        adjacency[n].sort()
    used = np.zeros(N_CABLES, dtype=bool)
    driver = np.full(N_CABLES, -1, dtype=np.int64)
    stack: list[tuple[int, int]] = [(0, -1)]
    while stack:
        node, _ = stack[-1]
        while adjacency[node] and used[adjacency[node][0][1]]:
            adjacency[node].pop(0)
        if adjacency[node]:
            nxt, c = adjacency[node].pop(0)
            used[c] = True
            driver[c] = node
            stack.append((nxt, c))
        else:
            stack.pop()
    return driver


@cache
def topology() -> Topology:
    """The structure's index tables (computed once, deterministic)."""
    q = neutral_nodes(1.0)
    d = np.linalg.norm(q[:, None, :] - q[None, :, :], axis=-1)
    bars = np.array([[2 * k, 2 * k + 1] for k in range(N_BARS)])
    cable_len = np.sqrt(6.0) / 4.0
    cables = np.array(
        [
            (i, j)
            for i, j in itertools.combinations(range(N_NODES), 2)
            if abs(d[i, j] - cable_len) < 1e-9
        ]
    )
    virtual = np.array(
        [(i, j) for i, j in itertools.combinations(range(N_NODES), 2) if abs(d[i, j] - 0.5) < 1e-9]
    )
    assert len(cables) == N_CABLES and len(virtual) == N_VIRTUAL

    edge_id: dict[tuple[int, int], int] = {}
    for c, (i, j) in enumerate(cables):
        edge_id[(int(i), int(j))] = c
    for v, (i, j) in enumerate(virtual):
        edge_id[(int(i), int(j))] = N_CABLES + v

    faces, ftype = [], []
    for tri in itertools.combinations(range(N_NODES), 3):
        pairs = [(tri[0], tri[1]), (tri[0], tri[2]), (tri[1], tri[2])]
        if not all(p in edge_id for p in pairs):
            continue
        virt = [p for p in pairs if edge_id[p] >= N_CABLES]
        if virt:
            (vi, vj) = virt[0]
            alpha = next(n for n in tri if n not in (vi, vj))
            rest = [vi, vj]
        else:
            alpha = tri[0]
            rest = [tri[1], tri[2]]
        beta, gamma = rest
        n = np.cross(q[beta] - q[alpha], q[gamma] - q[beta])
        centre = q[[alpha, beta, gamma]].mean(axis=0)
        if float(n @ centre) < 0.0:  # make the normal point outward
            beta, gamma = gamma, beta
        faces.append((alpha, beta, gamma))
        ftype.append(LAMBDA if virt else DELTA)
    assert len(faces) == N_FACES

    def eid(a: int, b: int) -> int:
        return edge_id[(min(a, b), max(a, b))]

    face_edges = np.array([[eid(a, b), eid(b, c), eid(c, a)] for a, b, c in faces])
    face_neighbors = np.full((N_FACES, 3), -1, dtype=np.int64)
    for f in range(N_FACES):
        for k in range(3):
            others = [g for g in range(N_FACES) if g != f and face_edges[f, k] in face_edges[g]]
            assert len(others) == 1
            face_neighbors[f, k] = others[0]

    node_bar = np.repeat(np.arange(N_BARS), 2)
    node_cables = np.array([np.flatnonzero((cables == n).any(axis=1)) for n in range(N_NODES)])
    return Topology(
        bars=_readonly(bars),
        cables=_readonly(cables),
        virtual_edges=_readonly(virtual),
        faces=_readonly(np.array(faces)),
        face_type=_readonly(np.array(ftype)),
        face_edges=_readonly(face_edges),
        face_neighbors=_readonly(face_neighbors),
        node_bar=_readonly(node_bar),
        node_cables=_readonly(node_cables),
        cable_module_node=_readonly(_module_assignment(cables)),
    )


@cache
def _cable_lookup(topo: Topology) -> dict[tuple[int, int], int]:
    return {(int(a), int(b)): c for c, (a, b) in enumerate(topo.cables)}


# Reference faces of the reduced space (Sec. 4.3): Delta_R and Lambda_R.
def reference_face(face_type: int) -> int:
    """The face the selection function relabels the bottom triangle onto (first of its type)."""
    topo = topology()
    return int(topo.delta_faces[0] if face_type == DELTA else topo.lambda_faces[0])


def face_adjacency_matrix() -> NDArray[np.bool_]:
    """``[20, 20]`` True where two faces share an edge."""
    topo = topology()
    adj = np.zeros((N_FACES, N_FACES), dtype=bool)
    for f in range(N_FACES):
        adj[f, topo.face_neighbors[f]] = True
    return adj
