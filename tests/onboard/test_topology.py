import itertools

import numpy as np

from onboard.robot.topology import (
    DELTA,
    LAMBDA,
    N_CABLES,
    face_adjacency_matrix,
    neutral_nodes,
    reference_face,
    topology,
)

B = 1.94


def test_counts_and_incidence():
    t = topology()
    assert t.bars.shape == (6, 2) and t.cables.shape == (24, 2) and t.virtual_edges.shape == (6, 2)
    assert t.faces.shape == (20, 3)
    assert (t.face_type == DELTA).sum() == 8 and (t.face_type == LAMBDA).sum() == 12
    assert sorted(t.bars.ravel()) == list(range(12))
    assert np.all(np.bincount(t.cables.ravel(), minlength=12) == 4)
    assert np.all(np.bincount(t.virtual_edges.ravel(), minlength=12) == 1)
    assert np.all(np.bincount(t.cable_module_node, minlength=12) == 2)
    for c, (a, b) in enumerate(t.cables):
        assert t.cable_module_node[c] in (a, b)
        assert t.cable_index(int(b), int(a)) == c


def test_neutral_geometry():
    q = neutral_nodes(B)
    t = topology()
    assert np.allclose(np.linalg.norm(q[t.bars[:, 0]] - q[t.bars[:, 1]], axis=1), B)
    cable_len = np.linalg.norm(q[t.cables[:, 0]] - q[t.cables[:, 1]], axis=1)
    assert np.allclose(cable_len, np.sqrt(6) / 4 * B)
    virt = np.linalg.norm(q[t.virtual_edges[:, 0]] - q[t.virtual_edges[:, 1]], axis=1)
    assert np.allclose(virt, B / 2)
    # the two bars of each axis pair are parallel and b/2 apart
    for k in range(0, 6, 2):
        d0 = q[t.bars[k, 1]] - q[t.bars[k, 0]]
        d1 = q[t.bars[k + 1, 1]] - q[t.bars[k + 1, 0]]
        assert np.allclose(d0, d1)
        assert np.isclose(np.linalg.norm(q[t.bars[k, 0]] - q[t.bars[k + 1, 0]]), B / 2)


def test_face_order_and_types():
    q = neutral_nodes(B)
    t = topology()
    edges = {frozenset(map(int, e)) for e in t.cables}
    virtual = {frozenset(map(int, e)) for e in t.virtual_edges}
    for f, (a, b, c) in enumerate(t.faces):
        n = np.cross(q[b] - q[a], q[c] - q[b])
        assert n @ q[[a, b, c]].mean(axis=0) > 0, "normal must point outward"
        sides = [frozenset((a, b)), frozenset((b, c)), frozenset((c, a))]
        if t.face_type[f] == DELTA:
            assert all(s in edges for s in sides)
        else:
            assert sides[1] in virtual, "on Lambda, alpha is opposite the virtual edge"
            assert sides[0] in edges and sides[2] in edges


def test_adjacency():
    t = topology()
    adj = face_adjacency_matrix()
    assert np.array_equal(adj, adj.T) and not adj.diagonal().any()
    assert np.all(adj.sum(axis=1) == 3)
    # Delta faces never share an edge; Lambda faces pair up across a virtual edge
    for f, g in itertools.combinations(range(20), 2):
        if adj[f, g] and t.face_type[f] == DELTA:
            assert t.face_type[g] == LAMBDA
    for f in t.lambda_faces:
        k = int(np.flatnonzero(t.face_edges[f] >= N_CABLES)[0])
        assert t.face_type[t.face_neighbors[f, k]] == LAMBDA
    assert t.face_type[reference_face(DELTA)] == DELTA
    assert t.face_type[reference_face(LAMBDA)] == LAMBDA


def test_numbering_doc_is_in_sync():
    from pathlib import Path

    from onboard.robot.tables import numbering_markdown

    doc = Path(__file__).resolve().parents[2] / "docs" / "numbering.md"
    assert doc.read_text() == numbering_markdown(), (
        "run: python -m onboard.robot.tables > docs/numbering.md"
    )
