"""ONNX export parity, kNN export parity and bundle verification (issue 4)."""

import json
import shutil

import numpy as np
import pytest

from onboard.bundle import Manifest, load_bundle, run_onnx, run_onnx_each
from onboard.bundle_writer import knn_graph, knn_rows, write_bundle
from onboard.errors import BundleError
from onboard.features import classifier_features
from onboard.robot.selection import SelectionRule
from onboard.robot.stall import StallRule
from toolchain.export import linear_policy_onnx, quickstep_onnx, skl2onnx_knn

pytest.importorskip("sklearn")


def _rows():
    """2,000 feature rows of 20 classes: the first 1,500 to fit, the rest to query."""
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(20, 24, 3))
    y = rng.integers(0, 20, 2000)
    return classifier_features(centres[y] + 0.3 * rng.normal(size=(2000, 24, 3))), y


ROWS, LABELS = _rows()[0][:1500], _rows()[1][:1500]


def _knn():
    from sklearn.neighbors import KNeighborsClassifier

    x, y = _rows()
    return KNeighborsClassifier(5).fit(x[:1500], y[:1500]), x[1500:], y[1500:]


def _graph(method="pruned", labels=None, k=5):
    """The bundles' classifier graph of ROWS (labels LABELS unless given)."""
    return knn_graph(ROWS, LABELS if labels is None else labels, k, method)


def test_linear_and_quickstep_policies_match_python():
    rng = np.random.default_rng(1)
    w, c = rng.normal(size=(45, 24)), rng.normal(size=24)
    y = rng.normal(size=(100, 45)).astype(np.float32)
    assert np.allclose(
        run_onnx(linear_policy_onnx(w, c), y), y @ w.astype(np.float32) + c, atol=1e-4
    )
    u = rng.uniform(0.25, 0.75, 24)
    assert np.allclose(run_onnx(quickstep_onnx(u), y), np.broadcast_to(u, (100, 24)), atol=1e-7)


@pytest.mark.parametrize("method", ["pruned", "matmul", "skl2onnx"])
def test_the_knn_graphs_equal_sklearn_on_every_sample(method):
    model, xt, _ = _knn()
    blob = skl2onnx_knn(model) if method == "skl2onnx" else _graph(method)
    assert np.array_equal(run_onnx(blob, xt).reshape(-1), model.predict(xt))
    assert np.array_equal(run_onnx_each(blob, xt[:200]).reshape(-1), model.predict(xt[:200]))


def test_pruned_knn_falls_back_to_the_full_search_when_the_candidates_may_miss(monkeypatch):
    import onboard.bundle_writer as export

    model, xt, _ = _knn()
    rng = np.random.default_rng(5)
    # queries far from every row (random directions): the 64 candidates by the 18-component
    # bound often miss a true neighbour there
    far = classifier_features(rng.normal(size=(300, 24, 3)))
    x = np.concatenate([xt[:200], far])
    expected = model.predict(x)
    assert np.array_equal(run_onnx_each(_graph(), x), expected)
    monkeypatch.setattr(export, "KNN_PRUNE_MARGIN", -1e9)  # never take the full search
    unchecked = run_onnx_each(_graph(), x)
    assert np.array_equal(unchecked[:200], expected[:200])  # near the rows the candidates suffice
    assert np.sum(unchecked[200:] != expected[200:]) > 0  # far from them the check is needed


def test_the_graph_is_built_from_rows_and_labels_and_matches_its_numpy_reference():
    """Issue 21: the bundle writer (onboard.bundle_writer) builds the classifier from rows and
    labels, without a scikit-learn object; its numpy reference answers as scikit-learn does."""
    from onboard.bundle_writer import knn_graph, knn_predict

    model, xt, _ = _knn()
    rows, labels = ROWS, LABELS
    expected = model.predict(xt)
    assert np.array_equal(knn_predict(rows, labels, 5, xt), expected)
    assert np.array_equal(
        run_onnx(knn_graph(rows, 3 * labels + 1, 5), xt).reshape(-1), 3 * expected + 1
    )


def test_the_knn_graph_keeps_class_labels_that_are_not_0_to_n():
    from sklearn.neighbors import KNeighborsClassifier

    _, xt, _ = _knn()
    sparse = KNeighborsClassifier(5).fit(ROWS, 3 * LABELS + 1)  # labels 1, 4, 7, ...
    pred = run_onnx(_graph(labels=3 * LABELS + 1), xt).reshape(-1)
    assert np.array_equal(pred, sparse.predict(xt))


def test_knn_rows_give_back_the_training_rows_labels_and_k():

    x, y, k = knn_rows(_graph(labels=3 * LABELS + 1, k=7))
    assert k == 7
    assert np.allclose(x, ROWS, atol=1e-6)
    assert np.array_equal(y, 3 * LABELS + 1)
    x, y, k = knn_rows(_graph("matmul", labels=3 * LABELS + 1, k=7))
    assert k == 7 and np.allclose(x, ROWS, atol=1e-6)
    legacy = _legacy_knn_graph(ROWS, 3 * LABELS + 1, 7)  # bundles written before
    x, y, k = knn_rows(legacy)
    assert k == 7 and np.allclose(x, ROWS, atol=1e-6)
    assert np.array_equal(y, 3 * LABELS + 1)
    with pytest.raises(ValueError, match="not a MatMul kNN"):
        knn_rows(quickstep_onnx(np.full(24, 0.5)))
    with pytest.raises(ValueError, match="not a MatMul kNN"):
        knn_rows(b"not onnx at all")


def _legacy_knn_graph(rows, labels, k):
    """The initializers the first MatMul kNN graph stored (-2 rows^T, one-hot, classes, k)."""
    from onnx import TensorProto, helper, numpy_helper

    classes = np.unique(labels)
    inits = {
        "minus_two_t": np.ascontiguousarray(-2.0 * np.asarray(rows, np.float32).T),
        "one_hot": np.eye(len(classes), dtype=np.float32)[np.searchsorted(classes, labels)],
        "classes": classes.astype(np.int64),
        "k": np.array([k], dtype=np.int64),
    }
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "minus_two_t"], ["d"])],
        "legacy",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, 72])],
        [helper.make_tensor_value_info("d", TensorProto.FLOAT, [None, None])],
        [numpy_helper.from_array(v, n) for n, v in inits.items()],
    )
    return helper.make_model(graph).SerializeToString()


def test_weighted_votes_go_through_skl2onnx():
    from sklearn.neighbors import KNeighborsClassifier

    _, xt, _ = _knn()
    weighted = KNeighborsClassifier(5, weights="distance").fit(ROWS, LABELS)
    blob = skl2onnx_knn(weighted)
    assert np.mean(run_onnx(blob, xt).reshape(-1) == weighted.predict(xt)) > 0.99


@pytest.fixture()
def bundle(tmp_path):
    model, _, _ = _knn()
    return write_bundle(
        tmp_path / "b",
        quickstep_onnx(np.full(24, 0.5)),
        _graph(),
        Manifest(1.94, controller="quickstep", system="Normal", terrain="flat"),
    )


def test_good_bundle_loads_and_runs(bundle):
    b = load_bundle(bundle)
    assert np.allclose(b.policy(np.zeros(45)), 0.5)
    assert 0 <= int(b.classify(np.zeros(72))) < 20


def test_flipped_byte_is_refused(bundle):
    p = bundle / "policy.onnx"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="policy file policy.onnx is corrupt"):
        load_bundle(bundle)


def test_missing_file_is_refused(bundle):
    (bundle / "classifier.onnx").unlink()
    with pytest.raises(BundleError, match="classifier file classifier.onnx is missing"):
        load_bundle(bundle)


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("layout_version", 99, "layout version 99"),
        ("format_version", 2, "format_version 2"),
        ("features_version", 0, "features version 0"),
        ("format", "zip", "format is 'zip'"),
        ("bar_length_m", -1, "implausible bar_length_m"),
        ("rest_bounds_b", [0.1, 0.9], r"outside the robot's range \[0.25, 0.75\] b"),
        ("rest_bounds_b", [0.6, 0.4], "rest_bounds_b must be"),
    ],
)
def test_wrong_versions_are_refused(bundle, key, value, match):
    m = json.loads((bundle / "manifest.json").read_text())
    m[key] = value
    (bundle / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=match):
        load_bundle(bundle)


@pytest.mark.parametrize(
    ("selection", "match"),
    [
        ({"delta_track_deg": 75}, "bad selection rule: delta_track_deg 75.0 is outside"),
        (
            {"hysteresis_deg": "lots"},
            "bad selection rule: selection hysteresis_deg must be a number",
        ),
        ("left", "bad selection rule: selection must be a table"),
    ],
)
def test_a_bad_selection_rule_is_refused(bundle, selection, match):
    m = json.loads((bundle / "manifest.json").read_text())
    m["selection"] = selection
    (bundle / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=match):
        load_bundle(bundle)


def test_the_manifest_has_a_typed_view(bundle):
    info = load_bundle(bundle).info
    assert info.rest_bounds_b == (0.25, 0.75) and info.policy_file == "policy.onnx"
    assert isinstance(info.bar_length_m, float) and info.controller


def test_the_selection_rule_travels_in_the_manifest(bundle, tmp_path):
    from onboard.control import PolicyStep

    assert load_bundle(bundle).selection.is_eq10  # no rule: Eq. 10
    model, _, _ = _knn()
    rule = {"delta_track_deg": -26.0, "hysteresis_deg": 30.0}
    steered = write_bundle(
        tmp_path / "s", quickstep_onnx(np.full(24, 0.5)), _graph(),
        Manifest(1.94, controller="quickstep", system="Normal", terrain="flat",
                 selection=SelectionRule.from_dict(rule)),
    )  # fmt: skip
    b = load_bundle(steered)
    assert b.selection.as_dict() == rule
    assert PolicyStep(b, 0.0, 3, (0.5, 1.5)).selector.rule == b.selection


def test_the_stall_rule_travels_in_the_manifest_and_a_bad_one_is_refused(bundle, tmp_path):
    from onboard.control import PolicyStep

    b = load_bundle(bundle)
    assert b.stall is None and PolicyStep(b, 0.0, 3, (0.5, 1.5)).stall is None  # the paper's
    rule = {"after_s": 3.0, "kick_s": 1.5, "angle_deg": 45.0}
    kicked = write_bundle(
        tmp_path / "k", quickstep_onnx(np.full(24, 0.5)), _graph(),
        Manifest(1.94, controller="gps-sync", system="Fast", terrain="ascent",
                 stall=StallRule.from_dict(rule)),
    )  # fmt: skip
    b = load_bundle(kicked)
    assert b.stall is not None and b.stall.as_dict() == rule
    assert PolicyStep(b, 0.0, 3, (0.5, 1.5)).stall.rule == b.stall  # type: ignore[union-attr]
    m = json.loads((kicked / "manifest.json").read_text())
    m["stall"] = {"after_s": 3.0, "kick_s": 1.5}
    (kicked / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="bad stall rule: stall needs exactly the keys"):
        load_bundle(kicked)


def test_the_manifest_view_is_what_the_written_document_parses_back_to(tmp_path):
    """``Manifest.to_json`` writes the one document shape ``Manifest.parse`` reads: a view with
    rules and non-default names comes back equal, and the written bundle loads with it."""
    view = Manifest(
        1.94, (0.3, 0.7), "gps-sync", "Fast", "rough",
        SelectionRule.from_dict({"delta_track_deg": -26.0, "hysteresis_deg": 30.0}),
        StallRule(3.0, 1.5, 45.0), "pol.onnx", "cls.onnx",
    )  # fmt: skip
    doc = view.to_json({"policy": "a" * 64, "classifier": "b" * 64}, command="x")
    assert Manifest.parse(json.loads(json.dumps(doc)), tmp_path) == view
    assert doc["command"] == "x" and doc["files"]["policy"] == {
        "name": "pol.onnx",
        "sha256": "a" * 64,
    }
    plain = Manifest(1.94).to_json({"policy": "a" * 64, "classifier": "b" * 64})
    assert "selection" not in plain and "stall" not in plain  # absent: Eq. 10, no rule
    out = write_bundle(tmp_path / "w", quickstep_onnx(np.full(24, 0.5)), _graph(), view)
    assert load_bundle(out).info == view and (out / "pol.onnx").is_file()


def test_missing_or_garbled_manifest_and_directory(bundle, tmp_path):
    with pytest.raises(BundleError, match="does not exist"):
        load_bundle(tmp_path / "nope")
    (bundle / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        load_bundle(bundle)
    (bundle / "manifest.json").unlink()
    with pytest.raises(BundleError, match="no manifest.json"):
        load_bundle(bundle)


def test_a_valid_onnx_of_the_wrong_shape_is_refused(bundle):
    m = json.loads((bundle / "manifest.json").read_text())
    # a classifier file in the policy slot: loads, but the test inference fails
    shutil.copy(bundle / "classifier.onnx", bundle / "policy.onnx")
    from onboard.bundle import sha256_file

    m["files"]["policy"]["sha256"] = sha256_file(bundle / "policy.onnx")
    (bundle / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError):
        load_bundle(bundle)


def test_a_layout_2_policy_is_refused_before_anything_is_written(tmp_path):
    from toolchain.gps.policy_net import PolicyNet, export_onnx

    wide = export_onnx(PolicyNet(47))  # reads the support tilt: simulator only
    with pytest.raises(ValueError, match="layout 2 policy runs in the simulator only"):
        write_bundle(
            tmp_path / "b", wide, _graph(),
            Manifest(1.94, controller="gps-sync", system="fast", terrain="rough"),
        )  # fmt: skip
    assert not (tmp_path / "b").exists() and not (tmp_path / "b.tmp").exists()
