"""The training CLI: config validation, checkpoints, and resume after a kill (issue 6)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests import shipped
from toolchain.gps.run import parse_experiment

TINY = """
system = "normal"
terrain = "flat"
iterations = 2
rollouts = 4
steps = 60
epochs = 5
workers = 1
init_quickstep = "{QS}"
max_points = 60

[cstep]
t_sub = 5
components = 2
min_class_points = 30
""".replace("{QS}", shipped.quickstep_json())


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match="'rollout'"):
        parse_experiment("rollout = 3")
    with pytest.raises(ValueError, match="'tsub'"):
        parse_experiment("[cstep]\ntsub = 3")
    e = parse_experiment(TINY)
    assert e.iterations == 2 and e.gps.rollouts == 4 and e.gps.cstep.t_sub == 5


def _train(cfg: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "toolchain",
            "train",
            "--config",
            str(cfg),
            "--out",
            str(out),
            "--no-progress",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _metrics(out: Path) -> list[dict]:
    p = out / "metrics.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines()] if p.exists() else []


def test_killed_training_resumes_and_continues_the_same_curve(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    straight = _train(cfg, tmp_path / "straight")
    out, _ = straight.communicate(timeout=600)
    assert straight.returncode == 0, out
    ref = _metrics(tmp_path / "straight")
    assert len(ref) == 2
    assert (tmp_path / "straight" / "policy.onnx").exists()
    assert (tmp_path / "straight" / "curve.png").exists()

    killed = _train(cfg, tmp_path / "killed")
    deadline = time.monotonic() + 600
    while len(_metrics(tmp_path / "killed")) < 1 and time.monotonic() < deadline:
        time.sleep(0.2)
    os.kill(killed.pid, signal.SIGKILL)  # in the middle of iteration 1
    killed.communicate()
    assert len(_metrics(tmp_path / "killed")) == 1
    resumed = _train(cfg, tmp_path / "killed")
    out, _ = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, out
    got = _metrics(tmp_path / "killed")
    assert [m["iteration"] for m in got] == [0, 1]
    for a, b in zip(ref, got, strict=True):  # the same seeds and weights: the same curve
        assert a["sample_cost"] == pytest.approx(b["sample_cost"], rel=1e-9)
        assert a["s_step_loss"] == pytest.approx(b["s_step_loss"], rel=1e-6)
    # the checkpoint keeps what the next iteration needs, typed, beside the network
    from toolchain.gps.run import _load_checkpoint
    from toolchain.gps.train import GpsState

    _, done, _, state = _load_checkpoint(tmp_path / "killed" / "checkpoint.pt")
    assert done == 2 and state == GpsState.after(got[-1])
    assert state.sample_cost == got[-1]["sample_cost"] and state.step_kl == got[-1]["step_kl"]


def test_a_run_directory_refuses_another_config(tmp_path):
    from toolchain.gps.run import train_run

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.toml").write_text("iterations = 9\n")
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(ValueError, match="another config"):
        train_run(TINY, tmp_path / "run", progress=False)


def test_a_training_config_randomises_the_reality_gap_by_name():
    from toolchain.gps.run import parse_experiment

    exp = parse_experiment('system = "normal"\n[perturb]\nmotor = 1\nspool = 2.0\n')
    assert exp.world.perturb == (("motor", 1.0), ("spool", 2.0))
    with pytest.raises(ValueError, match="motr"):
        parse_experiment("[perturb]\nmotr = 1\n")
    with pytest.raises(ValueError, match="table"):
        parse_experiment("perturb = 1\n")


def test_a_training_config_can_ask_for_a_gentler_rough():
    from toolchain.gps.run import parse_experiment

    assert parse_experiment('terrain = "rough"\n').world.rough_slope_deg == 44.0
    assert (
        parse_experiment('terrain = "rough"\nrough_slope_deg = 25.0\n').world.rough_slope_deg
        == 25.0
    )
    with pytest.raises(ValueError, match="rough_slope_deg must be in"):
        parse_experiment("rough_slope_deg = 90.0\n")


def test_a_training_config_can_ask_for_another_rough_field():
    """``rough_field`` builds the rollouts' ground as ``toolchain eval --rough-field`` does."""
    import numpy as np

    from sim.physics import terrain as T
    from toolchain.gps.run import curve_title, parse_experiment

    assert parse_experiment('terrain = "rough"\n').world.rough_field is None
    text = (
        'terrain = "rough"\nrough_field = {spacing_m = 0.5, correlation_m = 0.8, fine_share = 0}\n'
    )
    exp = parse_experiment(text)
    assert exp.world.rough_field == (0.5, 0.8, 0.0)
    w = exp.world
    assert w.rough_field == (0.5, 0.8, 0.0)
    want = T.make("rough", 0, rough_field=(0.5, 0.8, 0.0)).heights_m
    assert np.array_equal(T.make("rough", 0, rough_field=w.rough_field).heights_m, want)
    assert "field: 0.5 m grid, 0.8 m correlation" in curve_title(exp)
    for bad, says in (
        (
            'terrain = "flat"\nrough_field = {spacing_m = 0.5, correlation_m = 0.8, fine_share = 0}',
            "rough_field needs terrain",
        ),
        (
            'terrain = "rough"\nrough_field = {spacing_m = 0.5, correlation_m = 0.8}',
            "needs exactly the keys",
        ),
        (
            'terrain = "rough"\nrough_field = {spacing_m = 0.5, correlation_m = 0.1, fine_share = 0}',
            "correlation length must be in",
        ),
        ('terrain = "rough"\nrough_field = 1', "table"),
    ):
        with pytest.raises(ValueError, match=says):
            parse_experiment(bad + "\n", "x.toml")


def test_a_bad_config_is_one_line_and_makes_no_run_directory(tmp_path):
    """Issue 19: a wrong type or a negative count used to crash with a traceback after the run
    directory was made."""
    for text, says in (
        ("rollouts = -5\n", "rollouts: expected `int` >= 1"),
        ('rollouts = "100"\n', "rollouts: expected `int`, got `str`"),
        ("[cstep]\nt_sub = 0\n", "[cstep] t_sub: expected `int` >= 1"),
        ('system = "fastt"\n', "system must be one of"),
        ("iterations = 2.5\n", "iterations: expected `int`, got `float`"),
    ):
        cfg = tmp_path / "bad.toml"
        cfg.write_text(text)
        r = subprocess.run(
            [sys.executable, "-m", "toolchain", "train", "--config", str(cfg), "--out",
             str(tmp_path / "run")],
            capture_output=True, text=True,
        )  # fmt: skip
        assert r.returncode == 1 and r.stderr.count("\n") == 1, r.stderr
        assert says in r.stderr and str(cfg) in r.stderr, r.stderr
        assert not (tmp_path / "run").exists()


def test_fine_tuning_starts_from_one_iterations_policy_file(tmp_path):
    """Issue 16: a run may start from a ``policy-NNN.onnx`` (that iteration's network, which
    the checkpoint no longer holds); the loaded network computes what the file computes, and
    another network's file is refused by name."""
    import numpy as np
    import torch

    from onboard.bundle import onnx_policy
    from toolchain.export import linear_policy_onnx
    from toolchain.gps.policy_net import PolicyNet, export_onnx
    from toolchain.gps.run import load_init

    torch.manual_seed(3)
    net = PolicyNet()
    net.set_normalisation(np.random.default_rng(0).normal(size=(50, 45)))
    path = tmp_path / "policy-007.onnx"
    path.write_bytes(export_onnx(net))
    loaded = load_init(path)
    y = np.random.default_rng(1).normal(size=(5, 45)).astype(np.float32)
    with torch.no_grad():
        want = net(torch.as_tensor(y)).numpy()
        got = loaded(torch.as_tensor(y)).numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    np.testing.assert_allclose(onnx_policy(path.read_bytes())(y[0]), want[0], atol=1e-5)
    other = tmp_path / "linear.onnx"
    other.write_bytes(linear_policy_onnx(np.zeros((45, 24)), np.zeros(24)))
    with pytest.raises(ValueError, match="not a policy of this network"):
        load_init(other)


def test_the_learning_curve_names_a_gentler_rough():
    from toolchain.gps.run import curve_title, parse_experiment

    assert curve_title(parse_experiment('terrain = "rough"\n')) == "GPS-SyNC normal/rough"
    gentle = parse_experiment('system = "fast"\nterrain = "rough"\nrough_slope_deg = 25.0\n')
    assert curve_title(gentle) == "GPS-SyNC fast/rough (mean facet slope 25 degrees)"


def test_a_training_run_can_climb_an_ascent_on_a_mesh_it_is_not_tested_on():
    """Issue 18: training on Ascent names the incline and the mesh; the run's simulator is built
    from both (evaluations use mesh 0), and the curve's title names the incline."""
    from toolchain.gps.run import curve_title, parse_experiment

    exp = parse_experiment(
        'system = "fast"\nterrain = "ascent"\nslope_deg = 30.0\nterrain_seed = 1\n'
    )
    w = exp.world
    assert (w.terrain, w.slope_deg, w.terrain_seed) == ("ascent", 30.0, 1)
    assert curve_title(exp) == "GPS-SyNC fast/ascent (30 degrees)"
    assert parse_experiment("").world.terrain_seed == 0
    with pytest.raises(ValueError, match="slope_deg must be in"):
        parse_experiment('terrain = "ascent"\nslope_deg = 70.0\n')
    with pytest.raises(ValueError, match="terrain_seed"):
        parse_experiment("terrain_seed = -1\n")
