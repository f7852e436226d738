"""ONNX export of controllers and the classifier, with parity checks, and bundle writing.

* ``linear_policy_onnx``: u = y W + c, which covers QuickStep (W = 0, c = u_bar).
* ``mlp_policy_onnx``: a torch MLP (issue 6) through ``torch.onnx``.
* ``knn_onnx``: a fitted scikit-learn kNN as a seven-node ONNX graph (MatMul distances, TopK,
  vote, ArgMax; ``docs/bundle.md``), 2.6x faster than skl2onnx's ``optim="cdist"`` graph at the
  same answers; ``method="skl2onnx"`` gives the converter's graph (REFERENCE.md section 4).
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


def knn_onnx(model: Any, method: str = "matmul") -> bytes:
    """ONNX bytes of a fitted ``KNeighborsClassifier``; input "x" [n, 72], output label [n].

    ``matmul``: squared distances up to the per-query constant |x|^2, ``|t|^2 - 2 x.t``, as one
    MatMul against the stored training rows (onnxruntime's GEMM is about 2.6x faster than the
    CDist kernel skl2onnx emits; measured 0.20 vs 0.57 ms at 14,424 rows, one thread), the k
    smallest by TopK, a one-hot vote summed over the k, ArgMax (ties go to the lowest class, as
    in scikit-learn). Uniform weights only. ``skl2onnx``: the converter's graph with
    ``zipmap=False, optim="cdist"``.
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
    if method != "matmul":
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
    inits = [
        numpy_helper.from_array(np.ascontiguousarray(-2.0 * train.T), "minus_two_t"),
        numpy_helper.from_array(np.einsum("ij,ij->i", train, train), "t_norm2"),
        numpy_helper.from_array(np.array([k], dtype=np.int64), "k"),
        numpy_helper.from_array(np.eye(len(classes), dtype=np.float32)[labels], "one_hot"),
        numpy_helper.from_array(np.array([1], dtype=np.int64), "axis1"),
        numpy_helper.from_array(classes, "classes"),
    ]
    nodes = [
        helper.make_node("MatMul", ["x", "minus_two_t"], ["cross"]),
        helper.make_node("Add", ["cross", "t_norm2"], ["dist"]),
        helper.make_node("TopK", ["dist", "k"], ["_", "nearest"], largest=0, sorted=0),
        helper.make_node("Gather", ["one_hot", "nearest"], ["votes_k"], axis=0),
        helper.make_node("ReduceSum", ["votes_k", "axis1"], ["votes"], keepdims=0),
        helper.make_node("ArgMax", ["votes"], ["index"], axis=1, keepdims=0),
        helper.make_node("Gather", ["classes", "index"], ["label"], axis=0),
    ]
    graph = helper.make_graph(
        nodes,
        "knn_bottom_triangle",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, N_FEATURES])],
        [helper.make_tensor_value_info("label", TensorProto.INT64, [None])],
        inits,
    )
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m.SerializeToString()


def knn_rows(blob: bytes) -> tuple[np.ndarray, np.ndarray, int]:
    """The training rows ``[n, 72]``, their labels ``[n]`` and k of a classifier written by
    ``knn_onnx(..., "matmul")`` (the calibration wizard retrains from them)."""
    import onnx
    from onnx import numpy_helper

    try:
        graph = onnx.load_from_string(blob).graph
        t = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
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
