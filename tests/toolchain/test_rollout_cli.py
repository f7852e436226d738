import json

import numpy as np

from toolchain.cli import main
from toolchain.controllers import quickstep
from toolchain.pool import WorldSpec
from toolchain.rollout import collect, smooth_noise


def test_smooth_noise_amplitude_and_smoothness():
    rng = np.random.default_rng(0)
    n = smooth_noise(rng, 2000, 24, 0.08 * 1.94)
    assert np.isclose(n.std(), 0.08 * 1.94, rtol=1e-6)
    # smooth: consecutive steps are strongly correlated, unlike white noise
    c = np.corrcoef(n[:-1, 0], n[1:, 0])[0, 1]
    assert c > 0.9
    assert np.all(smooth_noise(rng, 10, 24, 0.0) == 0)


def test_collect_records_a_consistent_rollout():
    ep = WorldSpec().build()
    r = collect(ep, quickstep(np.full(24, 0.5), 1.94), seed=3, steps=20)
    assert r.steps == 20 and r.node_pos.shape == (21, 12, 3) and r.features.shape == (21, 72)
    assert np.all((r.action >= 0.25) & (r.action <= 0.75))
    r2 = collect(ep, quickstep(np.full(24, 0.5), 1.94), seed=3, steps=20)
    assert np.array_equal(r.node_pos, r2.node_pos), "same seed, same rollout"


def test_cli_pipeline_smoke(tmp_path, capsys):
    qs = tmp_path / "qs.json"
    assert (
        main(
            [
                "quickstep",
                "--iterations",
                "1",
                "--population",
                "3",
                "--elite",
                "2",
                "--trials",
                "1",
                "--trial-seconds",
                "1",
                "--workers",
                "1",
                "--out",
                str(qs),
            ]
        )
        == 0
    )
    assert len(json.loads(qs.read_text())["u_bar_b"]) == 24
    knn_dir = tmp_path / "knn"
    assert (
        main(
            [
                "knn",
                "--quickstep",
                str(qs),
                "--train-rollouts",
                "2",
                "--test-rollouts",
                "1",
                "--seconds",
                "2",
                "--workers",
                "1",
                "--no-progress",
                "--out",
                str(knn_dir),
            ]
        )
        == 0
    )
    rep = json.loads((knn_dir / "report.json").read_text())
    assert rep["onnx_equals_sklearn"] == rep["samples"] > 0
    ev = tmp_path / "eval"
    assert (
        main(
            [
                "eval",
                "--quickstep",
                str(qs),
                "--trials",
                "2",
                "--seconds",
                "2",
                "--workers",
                "1",
                "--no-progress",
                "--out",
                str(ev),
            ]
        )
        == 0
    )
    res = json.loads((ev / "results.json").read_text())
    assert res["seeds"] == [1_000_000, 1_000_001] and len(res["per_trial"]) == 2
    assert (ev / "tracks.png").stat().st_size > 5000
    bundle = tmp_path / "bundle"
    assert (
        main(
            [
                "bundle",
                "--quickstep",
                str(qs),
                "--classifier",
                str(knn_dir / "classifier.onnx"),
                "--evaluation",
                str(ev / "results.json"),
                "--out",
                str(bundle),
            ]
        )
        == 0
    )
    from onboard.bundle import load_bundle

    b = load_bundle(bundle)
    assert np.allclose(b.policy(np.zeros(45)), json.loads(qs.read_text())["u_bar_b"], atol=1e-6)
    assert "eval: trials=2" in capsys.readouterr().out


def test_run_policy_picks_an_iteration_and_names_a_missing_one(tmp_path):
    import pytest

    from toolchain.cli import _run_policy

    (tmp_path / "config.toml").write_text('system = "fast"\n')
    (tmp_path / "policy.onnx").write_bytes(b"latest")
    (tmp_path / "policy-003.onnx").write_bytes(b"third")
    assert _run_policy(tmp_path) == (b"latest", {"system": "fast"})
    assert _run_policy(tmp_path, 3)[0] == b"third"
    with pytest.raises(SystemExit, match="has no policy-004.onnx"):
        _run_policy(tmp_path, 4)
