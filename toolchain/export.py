"""ONNX export of the toolchain's controllers (the bundle format itself, and the classifier's
graph, are ``onboard.bundle`` / ``onboard.bundle_writer``).

* ``linear_policy_onnx``: u = y W + c, which covers QuickStep (W = 0, c = u_bar); the MLP's
  export is ``toolchain.gps.policy_net.export_onnx``.
* ``skl2onnx_knn``: skl2onnx's graph of a fitted scikit-learn kNN, for weighted votes and for
  comparison; the bundles' classifier is ``onboard.bundle_writer.knn_graph``, built from the
  rows and labels (docs/platform-facts.md section 4).
* ``average_policies``: the weight average of several networks of one architecture (the
  iterations of a training run, ``docs/training.md``).
* ``ensemble_policies``: one graph whose output is the mean of several policies' outputs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from onboard.bundle_writer import OPSET
from onboard.features import N_FEATURES
from onboard.robot.layout import ACT_DIM, OBS_DIM


def _policy_onnx(nodes: list[Any], name: str, initializers: list[Any]) -> bytes:
    """ONNX bytes of a policy graph: input "y" [n, 45] float32, output "u" [n, 24], checked."""
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", OBS_DIM])],
        [helper.make_tensor_value_info("u", TensorProto.FLOAT, ["n", ACT_DIM])],
        initializer=initializers,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="superball-toolchain"
    )
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def linear_policy_onnx(w: np.ndarray, c: np.ndarray) -> bytes:
    """ONNX bytes of u = y @ w + c; input "y" [n, 45] float32, output "u" [n, 24]."""
    from onnx import helper, numpy_helper

    w = np.asarray(w, dtype=np.float32).reshape(OBS_DIM, ACT_DIM)
    c = np.asarray(c, dtype=np.float32).reshape(ACT_DIM)
    return _policy_onnx(
        [
            helper.make_node("MatMul", ["y", "W"], ["yw"]),
            helper.make_node("Add", ["yw", "c"], ["u"]),
        ],
        "linear_policy",
        [numpy_helper.from_array(w, "W"), numpy_helper.from_array(c, "c")],
    )


def quickstep_onnx(u_bar: np.ndarray) -> bytes:
    return linear_policy_onnx(np.zeros((OBS_DIM, ACT_DIM)), u_bar)


def skl2onnx_knn(model: Any) -> bytes:
    """skl2onnx's graph of a fitted scikit-learn ``KNeighborsClassifier`` (``zipmap=False,
    optim="cdist"``): for distance-weighted votes, which ``onboard.bundle_writer.knn_graph``
    (built from the rows and labels, 2.6x faster at the same answers) does not cover, and for
    comparison (docs/platform-facts.md section 4)."""
    from skl2onnx import to_onnx
    from skl2onnx.common.data_types import FloatTensorType

    onx = to_onnx(
        model,
        initial_types=[("x", FloatTensorType([None, N_FEATURES]))],
        options={id(model): {"zipmap": False, "optim": "cdist"}},
        target_opset={"": OPSET, "ai.onnx.ml": 3},
    )
    return onx.SerializeToString()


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


def ensemble_policies(blobs: list[bytes]) -> bytes:
    """One ONNX policy whose output is the mean of ``blobs``' outputs (an output ensemble of a
    training run's iterations, ``docs/training.md``): each member's graph is copied under the
    prefix ``mK/``, all read the shared input ``y``, and ``u`` is the mean of their ``u``. The
    members need the policy interface (input ``y`` [n, 45], output ``u`` [n, 24]) but not the
    same architecture; ``ValueError`` says which member does not have it."""
    import onnx
    from onnx import helper, numpy_helper

    if not blobs:
        raise ValueError("no policies to combine")
    nodes: list[onnx.NodeProto] = []
    inits: list[onnx.TensorProto] = []
    outs: list[str] = []
    for k, blob in enumerate(blobs):
        m = onnx.load_from_string(blob)
        if [i.name for i in m.graph.input] != ["y"] or [o.name for o in m.graph.output] != ["u"]:
            raise ValueError(f"policy {k} is not a policy graph (input y, output u)")

        def name(t: str, k: int = k) -> str:
            return t if t in ("y", "") else f"m{k}/{t}"

        for init in m.graph.initializer:
            inits.append(numpy_helper.from_array(numpy_helper.to_array(init), name(init.name)))
        for node in m.graph.node:
            n = onnx.NodeProto()
            n.CopyFrom(node)
            n.name = name(node.name) if node.name else ""
            n.input[:] = [name(t) for t in node.input]
            n.output[:] = [name(t) for t in node.output]
            nodes.append(n)
        outs.append(name("u"))
    inv_n = np.array(1.0 / len(blobs), dtype=np.float32)
    nodes += [
        helper.make_node("Sum", outs, ["u_sum"]),
        helper.make_node("Mul", ["u_sum", "inv_n"], ["u"]),
    ]
    return _policy_onnx(nodes, "policy_ensemble", [*inits, numpy_helper.from_array(inv_n, "inv_n")])
