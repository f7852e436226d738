import numpy as np

from onboard.robot.symmetry import N_SYM, symmetry_group
from onboard.robot.topology import neutral_nodes, topology


def _graph_automorphisms() -> list[tuple[int, ...]]:
    """Brute-force (backtracking) all node permutations preserving bars and cables."""
    t = topology()
    kind = np.zeros((12, 12), dtype=int)
    for a, b in t.bars:
        kind[a, b] = kind[b, a] = 1
    for a, b in t.cables:
        kind[a, b] = kind[b, a] = 2
    found: list[tuple[int, ...]] = []

    def extend(p: list[int]) -> None:
        i = len(p)
        if i == 12:
            found.append(tuple(p))
            return
        for cand in range(12):
            if cand in p:
                continue
            if all(kind[i, k] == kind[cand, p[k]] for k in range(i)):
                extend([*p, cand])

    extend([])
    return found


def test_group_structure():
    g = symmetry_group()
    assert len(g.matrices) == N_SYM == 24
    assert g.proper.sum() == 12
    for m in g.matrices:
        assert np.allclose(m @ m.T, np.eye(3))
    ident = g.identity
    assert np.array_equal(g.node_perm[ident], np.arange(12))
    perms = {tuple(p) for p in g.node_perm}
    assert len(perms) == 24
    for j in range(24):
        assert g.compose(j, ident) == j == g.compose(ident, j)
        assert g.compose(j, int(g.inverse[j])) == ident
        for k in range(24):
            c = g.compose(j, k)
            assert tuple(g.node_perm[j][g.node_perm[k]]) in perms  # closure
            assert np.array_equal(g.node_perm[c], g.node_perm[j][g.node_perm[k]])
            assert np.allclose(g.matrices[c], g.matrices[j] @ g.matrices[k])


def test_matrices_realise_relabelings_on_neutral_shape():
    g = symmetry_group()
    q0 = neutral_nodes(1.94)
    for j in range(24):
        assert np.allclose(q0[g.node_perm[j]], q0 @ g.matrices[j].T)


def test_exactly_the_graph_automorphisms():
    g = symmetry_group()
    assert set(_graph_automorphisms()) == {tuple(p) for p in g.node_perm}


def test_maps_each_element_type_to_itself():
    g = symmetry_group()
    t = topology()
    cables = {frozenset(map(int, c)) for c in t.cables}
    bars = {frozenset(map(int, c)) for c in t.bars}
    virtual = {frozenset(map(int, c)) for c in t.virtual_edges}
    for j in range(24):
        p = g.node_perm[j]
        assert {frozenset(int(p[x]) for x in c) for c in cables} == cables
        assert {frozenset(int(p[x]) for x in c) for c in bars} == bars
        assert {frozenset(int(p[x]) for x in c) for c in virtual} == virtual
        assert sorted(g.cable_perm[j]) == list(range(24))
        assert sorted(g.bar_perm[j]) == list(range(6))
        assert np.array_equal(t.face_type[g.face_perm[j]], t.face_type)  # Delta->Delta, L->L
        for c, (a, b) in enumerate(t.cables):
            assert {int(p[a]), int(p[b])} == set(map(int, t.cables[g.cable_perm[j, c]]))


def test_face_stabilisers():
    """Each Delta has 3 relabelings onto Delta_R, each Lambda 2 onto Lambda_R (8*3 = 12*2 = 24)."""
    g = symmetry_group()
    t = topology()
    for f in range(20):
        n = int((g.face_perm[:, f] == f).sum())
        assert n == (3 if t.face_type[f] == 0 else 2)
