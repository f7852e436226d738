"""The bundle format's writer (the reader is ``onboard.bundle``; the format: ``docs/bundle.md``).

* ``knn_graph``: the bottom-triangle classifier as an ONNX graph, built from its training rows
  and labels (no scikit-learn object): MatMul distances, TopK, vote, ArgMax, with a pruned
  candidate search that always gives the brute-force answer;
* ``knn_rows``: the rows, labels and k back from such a graph (the calibration wizard retrains
  from them); ``knn_predict``: the same classifier in numpy (the reference the graph is checked
  against);
* ``write_bundle``: a bundle directory, written atomically, with its manifest.

It needs ``onnx`` (the ``bundle`` extra: ``pip install -e '.[bundle]'`` in a checkout, or the
wheel with ``[bundle]``), imported only when a graph is built or read, so the calibration wizard
can rebuild a bundle beside the robot without the training toolchain (torch, scikit-learn, the
simulator).
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from onboard.bundle import MANIFEST, Manifest, sha256_file
from onboard.features import N_FEATURES
from onboard.provenance import provenance
from onboard.robot.layout import LAYOUT_VERSION, OBS_DIM

OPSET = 17

KNN_PRUNE_COMPONENTS = 18  # principal components of the candidate search (pruned graph)
KNN_PRUNE_CANDIDATES = 64  # rows whose exact distance the pruned graph computes
KNN_PRUNE_MARGIN = 1e-4  # squared-distance slack for float32 rounding in the exactness check


def _pruned_search(
    train: np.ndarray, const: dict[str, np.ndarray], full: list[Any], vote: Any
) -> list[Any]:
    """``knn_graph``'s pruned search (its docstring): the nodes that find the k nearest among
    the candidates the principal components' bound leaves, and the ``If`` that falls back to
    the ``full`` search; adds its constants to ``const``."""
    from onnx import TensorProto, helper

    make = helper.make_node
    # principal axes of the rows (numpy SVD: deterministic, no scikit-learn at export)
    mean = train.mean(axis=0, dtype=np.float64)
    _, _, vt = np.linalg.svd(train - mean, full_matrices=False)
    axes_ = vt[:KNN_PRUNE_COMPONENTS].T.astype(np.float32)  # [72, m]
    mean32 = mean.astype(np.float32)
    z = (train - mean32) @ axes_
    const.update(
        mean=mean32,
        axes=axes_,
        minus_two_zt=np.ascontiguousarray(-2.0 * z.T),
        z_norm2=np.einsum("ij,ij->i", z, z),
        n_candidates=np.array([KNN_PRUNE_CANDIDATES], dtype=np.int64),
        axis2=np.array([2], dtype=np.int64),
        minus_two=np.array(-2.0, dtype=np.float32),
        margin=np.array(KNN_PRUNE_MARGIN, dtype=np.float32),
    )
    then_branch = helper.make_graph(
        [make("Identity", ["label_fast"], ["label_then"])],
        "exact_among_candidates",
        [],
        [helper.make_tensor_value_info("label_then", TensorProto.INT64, [None])],
    )
    else_branch = helper.make_graph(
        [*full, make("Identity", ["label_full"], ["label_else"])],
        "full_search",
        [],
        [helper.make_tensor_value_info("label_else", TensorProto.INT64, [None])],
    )
    return [
        make("ReduceSumSquare", ["x"], ["x_norm2"], axes=[1], keepdims=1),  # [n, 1]
        make("Sub", ["x", "mean"], ["x_centred"]),
        make("MatMul", ["x_centred", "axes"], ["zq"]),  # [n, m]
        make("ReduceSumSquare", ["zq"], ["zq_norm2"], axes=[1], keepdims=1),
        make("MatMul", ["zq", "minus_two_zt"], ["cross_z"]),
        make("Add", ["cross_z", "z_norm2"], ["bound_part"]),
        make("Add", ["bound_part", "zq_norm2"], ["bound"]),  # [n, N] <= exact distance^2
        make("TopK", ["bound", "n_candidates"], ["bound_c", "cand"], largest=0, sorted=0),
        make("Gather", ["rows", "cand"], ["cand_rows"], axis=0),  # [n, C, 72]
        make("Gather", ["t_norm2", "cand"], ["cand_norm2"], axis=0),  # [n, C]
        make("Unsqueeze", ["x", "axis2"], ["x_col"]),  # [n, 72, 1]
        make("MatMul", ["cand_rows", "x_col"], ["cross_c3"]),  # [n, C, 1]
        make("Squeeze", ["cross_c3", "axis2"], ["cross_c"]),
        make("Mul", ["cross_c", "minus_two"], ["cross_c2"]),
        make("Add", ["cross_c2", "cand_norm2"], ["dist_c_part"]),
        make("Add", ["dist_c_part", "x_norm2"], ["dist_c"]),  # exact distance^2 [n, C]
        *vote("dist_c", "fast", index_map="cand"),
        # exact iff the k-th distance found is below every bound left out (>= max bound_c)
        make("ReduceMax", ["kdist_fast"], ["kth"], axes=[1], keepdims=0),
        make("ReduceMax", ["bound_c"], ["bound_max"], axes=[1], keepdims=0),
        make("Add", ["kth", "margin"], ["kth_margin"]),
        make("LessOrEqual", ["kth_margin", "bound_max"], ["exact_each"]),
        make("Cast", ["exact_each"], ["exact_f"], to=TensorProto.FLOAT),
        make("ReduceMin", ["exact_f"], ["exact_all_f"], keepdims=0),
        make("Cast", ["exact_all_f"], ["exact_all"], to=TensorProto.BOOL),
        make("If", ["exact_all"], ["label"], then_branch=then_branch, else_branch=else_branch),
    ]


def knn_graph(rows: np.ndarray, labels: np.ndarray, k: int, method: str = "pruned") -> bytes:
    """The classifier graph of the k nearest neighbours among ``rows`` ``[n, 72]`` with their
    face ``labels`` ``[n]`` (uniform votes, euclidean distance: what scikit-learn's
    ``KNeighborsClassifier`` with those rows answers); input "x" [n, 72], output label [n].

    ``pruned`` (default; ``docs/bundle.md``): the exact k nearest neighbours, found cheaply. A
    lower bound of every row's squared distance comes from the rows' first 18 principal
    components (a projection onto orthonormal axes never lengthens a difference); the 64 rows
    with the smallest bounds get their exact distance and the k nearest of them vote. If the
    k-th of those exact distances is not below every bound left out (some query far from all
    rows), an ``If`` node answers with the full search instead, so the answer is always the
    brute-force one. About 5x less work per query than ``matmul`` on the shipped 21,636 rows.
    ``matmul``: the full search: squared distances up to the per-query constant |x|^2,
    ``|t|^2 - 2 x.t``, as one MatMul against all rows (onnxruntime's GEMM is about 2.6x faster
    than the CDist kernel skl2onnx emits), the k smallest by TopK, a one-hot vote summed over
    the k, ArgMax (ties go to the lowest class, as in scikit-learn). Uniform weights only.
    """
    if method not in ("matmul", "pruned"):
        raise ValueError(f"unknown kNN export method {method!r}")
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    train = np.asarray(rows, dtype=np.float32)
    classes, labels = np.unique(np.asarray(labels, dtype=np.int64), return_inverse=True)
    k = int(k)
    if (
        train.ndim != 2
        or train.shape[1] != N_FEATURES
        or len(classes) == 0
        or not 0 < k <= len(train)
    ):
        raise ValueError(f"kNN with {train.shape} training rows and k={k} cannot be exported")
    pruned = method == "pruned" and len(train) > 2 * KNN_PRUNE_CANDIDATES
    const = {
        "rows": train,
        "t_norm2": np.einsum("ij,ij->i", train, train),
        "k": np.array([k], dtype=np.int64),
        "one_hot": np.eye(len(classes), dtype=np.float32)[labels],
        "axis1": np.array([1], dtype=np.int64),
        "classes": classes,
    }
    make = helper.make_node

    def vote(dist: str, tag: str, index_map: str | None = None) -> list[Any]:
        """TopK of ``dist`` -> one-hot votes -> label ``label_<tag>``."""
        nearest = f"nearest_{tag}"
        nodes = [make("TopK", [dist, "k"], [f"kdist_{tag}", nearest], largest=0, sorted=0)]
        if index_map is not None:  # positions among the candidates -> row indices
            nodes.append(make("GatherElements", [index_map, nearest], [f"rows_{tag}"], axis=1))
            nearest = f"rows_{tag}"
        return nodes + [
            make("Gather", ["one_hot", nearest], [f"votes_k_{tag}"], axis=0),
            make("ReduceSum", [f"votes_k_{tag}", "axis1"], [f"votes_{tag}"], keepdims=0),
            make("ArgMax", [f"votes_{tag}"], [f"index_{tag}"], axis=1, keepdims=0),
            make("Gather", ["classes", f"index_{tag}"], [f"label_{tag}"], axis=0),
        ]

    full = [
        make("Gemm", ["x", "rows"], ["cross_full"], alpha=-2.0, transB=1),
        make("Add", ["cross_full", "t_norm2"], ["dist_full"]),
        *vote("dist_full", "full"),
    ]
    label = helper.make_tensor_value_info("label", TensorProto.INT64, [None])
    if not pruned:
        nodes = [*full, make("Identity", ["label_full"], ["label"])]
    else:
        nodes = _pruned_search(train, const, full, vote)
    graph = helper.make_graph(
        nodes,
        "knn_bottom_triangle",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, N_FEATURES])],
        [label],
        [numpy_helper.from_array(v, n) for n, v in const.items()],
    )
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m.SerializeToString()


def knn_rows(blob: bytes) -> tuple[np.ndarray, np.ndarray, int]:
    """The training rows ``[n, 72]``, their labels ``[n]`` and k of a classifier written by
    ``knn_graph(..., "pruned" | "matmul")``, or by the first version of the MatMul graph, which
    stored ``-2 rows^T`` (the calibration wizard retrains from them)."""
    import onnx
    from onnx import numpy_helper

    try:
        graph = onnx.load_from_string(blob).graph
        t = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
        if "rows" in t:
            train = np.asarray(t["rows"], dtype=np.float32)
        else:
            train = (-0.5 * t["minus_two_t"]).T.astype(np.float32)
        labels = t["classes"][np.argmax(t["one_hot"], axis=1)].astype(np.int64)
        k = int(t["k"][0])
    except Exception as err:  # noqa: BLE001 - any unreadable graph gets the same message
        raise ValueError(
            f"not a MatMul kNN classifier (onboard.bundle_writer.knn_graph): {err}"
        ) from err
    if train.shape[1] != N_FEATURES or len(labels) != len(train):
        raise ValueError(f"kNN rows of shape {train.shape} with {len(labels)} labels")
    return train, labels, k


def knn_predict(rows: np.ndarray, labels: np.ndarray, k: int, x: np.ndarray) -> np.ndarray:
    """The faces the k nearest ``rows`` (euclidean, uniform votes; a tie goes to the lowest
    face, as in scikit-learn) vote for each row of ``x`` ``[m, 72]``: the numpy reference of
    ``knn_graph``."""
    rows = np.asarray(rows, dtype=np.float64)
    classes, idx = np.unique(np.asarray(labels, dtype=np.int64), return_inverse=True)
    out = np.empty(len(x), dtype=np.int64)
    norms = np.einsum("ij,ij->i", rows, rows)
    for start in range(0, len(x), 512):
        q = np.asarray(x[start : start + 512], dtype=np.float64)
        d = norms[None, :] - 2.0 * q @ rows.T
        near = np.argpartition(d, k - 1, axis=1)[:, :k]
        votes = np.zeros((len(q), len(classes)), dtype=np.int64)
        np.add.at(votes, (np.arange(len(q))[:, None], idx[near]), 1)
        out[start : start + len(q)] = classes[np.argmax(votes, axis=1)]
    return out


def write_bundle(
    out: Path,
    policy_onnx: bytes,
    classifier_onnx: bytes,
    manifest: Manifest,
    *,
    evaluation: dict[str, Any] | None = None,
    classifier_report: dict[str, Any] | None = None,
    command: str = "",
) -> Path:
    """Write a bundle directory (replacing ``out`` atomically) and return its path: the two
    models under ``manifest``'s file names and the manifest document (``Manifest.to_json``)
    with these reports, the time and the provenance. A policy that does not read the
    service's observation (layout ``LAYOUT_VERSION``, ``[n, 45]``: a layout 2 policy is for
    the simulator only, ``docs/layout.md``) is refused first."""
    from onboard.bundle import policy_layout

    layout = policy_layout(policy_onnx)
    if layout != LAYOUT_VERSION:
        raise ValueError(
            f"the policy reads observation layout {layout}; the onboard service gives it "
            f"[n, {OBS_DIM}] (observation layout {LAYOUT_VERSION}, docs/layout.md): a layout "
            f"{layout} policy runs in the simulator only"
        )
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    files = {"policy": manifest.policy_file, "classifier": manifest.classifier_file}
    (tmp / files["policy"]).write_bytes(policy_onnx)
    (tmp / files["classifier"]).write_bytes(classifier_onnx)
    doc = manifest.to_json(
        {role: sha256_file(tmp / name) for role, name in files.items()},
        evaluation=evaluation or {},
        classifier_report=classifier_report or {},
        created=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        command=command,
        provenance=provenance(),
    )
    (tmp / MANIFEST).write_text(json.dumps(doc, indent=1) + "\n")
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return out
