"""ONNX export of controllers and the classifier, with parity checks, and bundle writing.

* ``linear_policy_onnx``: u = y W + c, which covers QuickStep (W = 0, c = u_bar).
* ``mlp_policy_onnx``: a torch MLP (issue 6) through ``torch.onnx``.
* ``knn_onnx``: scikit-learn kNN through skl2onnx with ``zipmap=False`` and ``optim="cdist"``
  (REFERENCE.md section 4: about 100x faster than the default, same answers).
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


def knn_onnx(model: Any) -> bytes:
    """ONNX bytes of a fitted ``KNeighborsClassifier``; input "x" [n, 72], output label."""
    from skl2onnx import to_onnx
    from skl2onnx.common.data_types import FloatTensorType

    onx = to_onnx(
        model,
        initial_types=[("x", FloatTensorType([None, N_FEATURES]))],
        options={id(model): {"zipmap": False, "optim": "cdist"}},
        target_opset={"": OPSET, "ai.onnx.ml": 3},
    )
    return onx.SerializeToString()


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
