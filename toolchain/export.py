"""ONNX export of controllers and the classifier, with parity checks, and bundle writing.

* ``linear_policy_onnx``: u = y W + c, which covers QuickStep (W = 0, c = u_bar).
* ``mlp_policy_onnx``: a torch MLP (issue 6) through ``torch.onnx``.
* ``knn_onnx``: a fitted scikit-learn kNN as a seven-node ONNX graph (MatMul distances, TopK,
  vote, ArgMax; ``docs/bundle.md``), 2.6x faster than skl2onnx's ``optim="cdist"`` graph at the
  same answers; ``method="skl2onnx"`` gives the converter's graph (docs/platform-facts.md section 4).
* ``average_policies``: the weight average of several networks of one architecture (the
  iterations of a training run, ``docs/training.md``).
* ``write_bundle``: the directory format that ``onboard.bundle.load_bundle`` verifies.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from onboard.bundle import (
    BUNDLE_FORMAT,
    BUNDLE_FORMAT_VERSION,
    MANIFEST,
    inference_session,
    sha256_file,
)
from onboard.features import FEATURES_VERSION, N_FEATURES
from onboard.robot.layout import ACT_DIM, LAYOUT_VERSION, OBS_DIM, REST_MAX_B, REST_MIN_B

OPSET = 17


def linear_policy_onnx(w: np.ndarray, c: np.ndarray) -> bytes:
    """ONNX bytes of u = y @ w + c; input "y" [n, 45] float32, output "u" [n, 24]."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = np.asarray(w, dtype=np.float32).reshape(OBS_DIM, ACT_DIM)
    c = np.asarray(c, dtype=np.float32).reshape(ACT_DIM)
    graph = helper.make_graph(
        [
            helper.make_node("MatMul", ["y", "W"], ["yw"]),
            helper.make_node("Add", ["yw", "c"], ["u"]),
        ],
        "linear_policy",
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", OBS_DIM])],
        [helper.make_tensor_value_info("u", TensorProto.FLOAT, ["n", ACT_DIM])],
        initializer=[numpy_helper.from_array(w, "W"), numpy_helper.from_array(c, "c")],
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="superball-toolchain"
    )
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def quickstep_onnx(u_bar: np.ndarray) -> bytes:
    return linear_policy_onnx(np.zeros((OBS_DIM, ACT_DIM)), u_bar)


KNN_PRUNE_COMPONENTS = 18  # principal components of the candidate search (pruned graph)
KNN_PRUNE_CANDIDATES = 64  # rows whose exact distance the pruned graph computes
KNN_PRUNE_MARGIN = 1e-4  # squared-distance slack for float32 rounding in the exactness check


def knn_onnx(model: Any, method: str = "pruned") -> bytes:
    """ONNX bytes of a fitted ``KNeighborsClassifier``; input "x" [n, 72], output label [n].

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
    ``skl2onnx``: the converter's graph with ``zipmap=False, optim="cdist"``.
    """
    if method == "skl2onnx":
        from skl2onnx import to_onnx
        from skl2onnx.common.data_types import FloatTensorType

        onx = to_onnx(
            model,
            initial_types=[("x", FloatTensorType([None, N_FEATURES]))],
            options={id(model): {"zipmap": False, "optim": "cdist"}},
            target_opset={"": OPSET, "ai.onnx.ml": 3},
        )
        return onx.SerializeToString()
    if method not in ("matmul", "pruned"):
        raise ValueError(f"unknown kNN export method {method!r}")
    if model.weights != "uniform" or model.effective_metric_ != "euclidean":
        raise ValueError("the matmul kNN export covers uniform weights and the euclidean metric")
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    train = np.asarray(model._fit_X, dtype=np.float32)
    labels = np.asarray(model._y, dtype=np.int64)  # indices into classes_
    classes = np.asarray(model.classes_, dtype=np.int64)
    k = int(model.n_neighbors)
    if train.shape[1] != N_FEATURES or not 0 < k <= len(train):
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
        nodes = [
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
    ``knn_onnx(..., "pruned" | "matmul")``, or by the first version of the MatMul graph, which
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
        raise ValueError(f"not a MatMul kNN classifier (toolchain.export.knn_onnx): {err}") from err
    if train.shape[1] != N_FEATURES or len(labels) != len(train):
        raise ValueError(f"kNN rows of shape {train.shape} with {len(labels)} labels")
    return train, labels, k


FIXED_INITIALIZERS = ("obs_mean", "obs_std")  # input normalisation: equal, never averaged


def average_policies(blobs: list[bytes]) -> bytes:
    """One ONNX policy whose weights are the mean of ``blobs``' (Polyak averaging of a training
    run's iterations). The graphs must be the same apart from the weights: the same nodes, the
    same initializer names and shapes, and the same input normalisation (``FIXED_INITIALIZERS``);
    otherwise ``ValueError`` says what differs."""
    import onnx
    from onnx import numpy_helper

    if not blobs:
        raise ValueError("no policies to average")
    models = [onnx.load_from_string(b) for b in blobs]
    base = models[0]
    ops = [(n.op_type, tuple(n.input), tuple(n.output)) for n in base.graph.node]
    weights = [{i.name: numpy_helper.to_array(i) for i in m.graph.initializer} for m in models]
    for k, (m, w) in enumerate(zip(models, weights, strict=True)):
        if [(n.op_type, tuple(n.input), tuple(n.output)) for n in m.graph.node] != ops:
            raise ValueError(f"policy {k} has another graph than policy 0")
        if {n: a.shape for n, a in w.items()} != {n: a.shape for n, a in weights[0].items()}:
            raise ValueError(f"policy {k} has other weights (names or shapes) than policy 0")
        for name in FIXED_INITIALIZERS:
            if name in w and not np.array_equal(w[name], weights[0][name]):
                raise ValueError(f"policy {k} normalises its input differently ({name})")
    out = onnx.ModelProto()
    out.CopyFrom(base)
    for init in out.graph.initializer:
        arrays = [w[init.name] for w in weights]
        if init.name not in FIXED_INITIALIZERS and np.issubdtype(arrays[0].dtype, np.floating):
            mean = np.mean(np.stack(arrays).astype(np.float64), axis=0).astype(arrays[0].dtype)
            init.CopyFrom(numpy_helper.from_array(mean, init.name))
    onnx.checker.check_model(out)
    return out.SerializeToString()


def run_onnx(blob: bytes, x: np.ndarray) -> np.ndarray:
    """First output of an ONNX model on ``x`` (float32), one thread."""
    s = inference_session(blob)
    return np.asarray(s.run(None, {s.get_inputs()[0].name: np.asarray(x, dtype=np.float32)})[0])


def run_onnx_each(blob: bytes, x: np.ndarray) -> np.ndarray:
    """``run_onnx`` one row at a time, as the robot calls it (a batch takes the pruned kNN's
    full-search branch as soon as one of its rows needs it; one row at a time checks the branch
    each row takes on the robot)."""
    s = inference_session(blob)
    name = s.get_inputs()[0].name
    rows = np.asarray(x, dtype=np.float32)
    return np.concatenate(
        [np.asarray(s.run(None, {name: rows[i : i + 1]})[0]) for i in range(len(rows))]
    )


def write_bundle(
    out: Path,
    policy_onnx: bytes,
    classifier_onnx: bytes,
    *,
    bar_length_m: float,
    controller: str,
    system: str,
    terrain: str,
    evaluation: dict[str, Any] | None = None,
    classifier_report: dict[str, Any] | None = None,
    command: str = "",
    selection: dict[str, float] | None = None,
) -> Path:
    """Write a bundle directory (replacing ``out`` atomically) and return its path."""
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    (tmp / "policy.onnx").write_bytes(policy_onnx)
    (tmp / "classifier.onnx").write_bytes(classifier_onnx)
    manifest = {
        "format": BUNDLE_FORMAT,
        "format_version": BUNDLE_FORMAT_VERSION,
        "layout_version": LAYOUT_VERSION,
        "features_version": FEATURES_VERSION,
        "bar_length_m": bar_length_m,
        "rest_bounds_b": [REST_MIN_B, REST_MAX_B],
        "controller": controller,
        "training": {"system": system, "terrain": terrain},
        **({"selection": selection} if selection else {}),
        "evaluation": evaluation or {},
        "classifier_report": classifier_report or {},
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "command": command,
        "files": {
            "policy": {"name": "policy.onnx", "sha256": sha256_file(tmp / "policy.onnx")},
            "classifier": {
                "name": "classifier.onnx",
                "sha256": sha256_file(tmp / "classifier.onnx"),
            },
        },
    }
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return out
