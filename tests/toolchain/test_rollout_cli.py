import json

import numpy as np
import pytest

from sim.physics.worldspec import WorldSpec
from tests import shipped
from toolchain.cli import main
from toolchain.controllers import BundlePolicy, QuickStepFile, quickstep
from toolchain.rollout import collect, smooth_noise
from toolchain.runs import RunError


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


def test_a_training_rollout_on_ascent_runs_the_ascent_task():
    """Issue 18: on Ascent the rollouts start at the slope's foot and chase the six uphill
    waypoints, as the Ascent evaluation does, instead of a meander that runs off downhill."""
    ep = WorldSpec(terrain="ascent", terrain_seed=1).build()
    r = collect(ep, quickstep(np.full(24, 0.5), 1.94), seed=3, steps=2)
    assert len(ep.tracker.points) == 6 and np.allclose(np.diff(ep.tracker.points[:, 0]), 0.5 * 1.94)
    assert r.node_pos[0, :, 0].mean() < 0 and np.all(r.goal[:, 0] > 0.9), "from the foot, uphill"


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
    shape = json.loads(qs.read_text())["u_bar_b"]
    steer = ["steer", "--quickstep", str(qs), "--offsets=-26,0", "--hysteresis", "0,30"]
    assert main([*steer, "--trials", "1", "--seconds", "2", "--workers", "1", "--no-progress"]) == 0
    q = json.loads(qs.read_text())
    assert q["u_bar_b"] == shape, "steer must not change the shape"
    assert len(q["steer"]["grid"]) == 4 and q["steer"]["seed_base"] == 4_000_000
    best = max(q["steer"]["grid"], key=lambda p: (p["hits"], p["forward_cm_s"]))
    assert q["selection"] == {
        "delta_track_deg": best["delta_track_deg"],
        "hysteresis_deg": best["hysteresis_deg"],
    }
    q["selection"] = {"delta_track_deg": -26.0, "hysteresis_deg": 30.0}  # a rule that is not Eq. 10
    qs.write_text(json.dumps(q))
    rc = main([*steer[:3], "--offsets=-70", "--trials", "1", "--workers", "1", "--no-progress"])
    assert rc == 2 and "outside" in capsys.readouterr().err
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
    prov = res["provenance"]  # what made it: the commit, the libraries, the seeds, the trials
    assert prov["seed_base"] == 1_000_000 and prov["libraries"]["dartpy"]
    assert set(prov["fingerprint"]) == {"sim", "terrain", "start", "task", "controller"}
    int(prov["fingerprint"]["controller"], 16)  # a short hash of the QuickStep file's bytes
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
    assert b.selection.as_dict() == {"delta_track_deg": -26.0, "hysteresis_deg": 30.0}
    assert BundlePolicy(str(bundle)).reduced(1.94).selection == b.selection
    assert QuickStepFile(str(qs)).reduced(1.94).selection == b.selection
    assert "eval: trials=2" in capsys.readouterr().out


def test_run_policy_picks_an_iteration_and_names_a_missing_one(tmp_path):

    from toolchain.runs import run_policy as _run_policy

    (tmp_path / "config.toml").write_text('system = "fast"\n')
    (tmp_path / "policy.onnx").write_bytes(b"latest")
    (tmp_path / "policy-003.onnx").write_bytes(b"third")
    assert _run_policy(tmp_path) == (b"latest", {"system": "fast"})
    assert _run_policy(tmp_path, 3)[0] == b"third"
    with pytest.raises(RunError, match="has no policy-004.onnx"):
        _run_policy(tmp_path, 4)


def _three_iteration_run(run, obs, shift=0.0):
    """A run directory with policy-000..002.onnx: three seeded networks, member i normalising
    its input by ``obs + i * shift``. Returns the networks and their ONNX bytes."""
    import torch

    from toolchain.gps.policy_net import PolicyNet, export_onnx

    nets = []
    for seed in range(3):
        torch.manual_seed(seed)
        net = PolicyNet()
        net.set_normalisation(obs + seed * shift)
        nets.append(net)
    blobs = [export_onnx(n) for n in nets]
    (run / "config.toml").write_text('system = "fast"\n')
    for i, b in enumerate(blobs):
        (run / f"policy-{i:03d}.onnx").write_bytes(b)
    return nets, blobs


def test_averaged_policy_is_the_weight_mean_and_mismatches_are_refused(tmp_path):
    import onnx
    import torch
    from onnx import numpy_helper

    from onboard.bundle import run_onnx
    from toolchain.export import average_policies
    from toolchain.gps.policy_net import PolicyNet, export_onnx
    from toolchain.runs import run_policy as _run_policy

    rng = np.random.default_rng(0)
    obs = rng.normal(size=(200, 45))
    nets, blobs = _three_iteration_run(tmp_path, obs)

    # the average net, built in torch, answers like the averaged ONNX graph
    mean_net = PolicyNet()
    with torch.no_grad():
        for name, p in mean_net.state_dict().items():
            p.copy_(torch.stack([n.state_dict()[name] for n in nets]).mean(0))
    y = obs[:16].astype(np.float32)
    avg = average_policies(blobs)
    assert np.allclose(run_onnx(avg, y), run_onnx(export_onnx(mean_net), y), atol=1e-5)
    assert not np.allclose(run_onnx(avg, y), run_onnx(blobs[2], y), atol=1e-3)
    # --average 2 ending at the last iteration is iterations 1 and 2
    two, cfg = _run_policy(tmp_path, None, 2)
    assert cfg == {"system": "fast"}
    assert np.allclose(run_onnx(two, y), run_onnx(average_policies(blobs[1:]), y), atol=1e-6)
    with pytest.raises(RunError, match="missing"):
        _run_policy(tmp_path, 1, 3)  # would need iteration -1
    # another input normalisation cannot be averaged
    other = PolicyNet()
    other.set_normalisation(obs * 2.0)
    with pytest.raises(ValueError, match="normalises its input differently"):
        average_policies([blobs[0], export_onnx(other)])
    m = onnx.load_from_string(blobs[0])
    w = next(i for i in m.graph.initializer if i.name not in ("obs_mean", "obs_std"))
    w.CopyFrom(numpy_helper.from_array(np.zeros((3, 3), np.float32), w.name))
    with pytest.raises(ValueError, match="other weights"):
        average_policies([blobs[0], m.SerializeToString()])


def test_ensembled_policy_answers_the_mean_of_its_members(tmp_path):
    from onboard.bundle import run_onnx
    from toolchain.export import ensemble_policies, linear_policy_onnx
    from toolchain.runs import run_policy as _run_policy

    rng = np.random.default_rng(1)
    obs = rng.normal(size=(200, 45))
    _, blobs = _three_iteration_run(tmp_path, obs, shift=1.0)  # members may normalise differently
    y = obs[:16].astype(np.float32)
    outs = [run_onnx(b, y) for b in blobs]
    assert np.allclose(run_onnx(ensemble_policies(blobs), y), np.mean(outs, axis=0), atol=1e-6)
    # --ensemble 2 ending at iteration 1 is iterations 0 and 1
    two, _ = _run_policy(tmp_path, 1, None, 2)
    assert np.allclose(run_onnx(two, y), (outs[0] + outs[1]) / 2, atol=1e-6)
    assert not np.allclose(run_onnx(two, y), outs[1], atol=1e-3)
    # another architecture with the policy interface can be a member too
    lin = linear_policy_onnx(np.zeros((45, 24)), np.full(24, 0.5))
    mixed = ensemble_policies([blobs[0], lin])
    assert np.allclose(run_onnx(mixed, y), (outs[0] + 0.5) / 2, atol=1e-6)
    with pytest.raises(RunError, match="not both"):
        _run_policy(tmp_path, None, 2, 2)
    with pytest.raises(RunError, match="--ensemble 3 ending at iteration 1"):
        _run_policy(tmp_path, 1, None, 3)
    with pytest.raises(ValueError, match="no policies"):
        ensemble_policies([])
    import onnx

    other = onnx.load_from_string(blobs[0])
    other.graph.input[0].name = "x"
    with pytest.raises(ValueError, match="policy 1 is not a policy graph"):
        ensemble_policies([blobs[0], other.SerializeToString()])


def test_eval_takes_a_policy_file(tmp_path, capsys):

    from toolchain.gps.policy_net import PolicyNet, export_onnx

    (tmp_path / "p.onnx").write_bytes(export_onnx(PolicyNet()))
    out = tmp_path / "eval"
    args = ["eval", "--policy", str(tmp_path / "p.onnx"), "--trials", "1", "--seconds", "2"]
    assert main([*args, "--workers", "1", "--no-progress", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["controller"] == "p" and len(res["per_trial"]) == 1
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--policy", str(tmp_path / "missing.onnx"), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and "no such file" in err and len(err.splitlines()) == 1


def test_eval_runs_several_policy_files_as_one_output_ensemble(tmp_path, capsys, monkeypatch):
    """``--policy A --policy B``: the mean of their outputs, trial for trial the same as a file
    holding ``ensemble_policies([A, B])``; a member without the policy interface is a usage
    error, not a traceback. The record's command line is quoted (a ``--name`` with spaces)."""
    import shlex
    import sys

    import onnx

    from toolchain.export import ensemble_policies, linear_policy_onnx

    a = linear_policy_onnx(np.zeros((45, 24)), np.full(24, 0.35))
    b = linear_policy_onnx(np.zeros((45, 24)), np.full(24, 0.65))
    for name, blob in (("a", a), ("b", b), ("ab", ensemble_policies([a, b]))):
        (tmp_path / f"{name}.onnx").write_bytes(blob)
    common = ["--trials", "1", "--seconds", "2", "--workers", "1", "--no-progress"]
    two = ["eval", "--policy", str(tmp_path / "a.onnx"), "--policy", str(tmp_path / "b.onnx")]
    assert main([*two, *common, "--out", str(tmp_path / "two")]) == 0
    for name in ("ab", "a"):
        one = ["eval", "--policy", str(tmp_path / f"{name}.onnx"), *common]
        assert main([*one, "--out", str(tmp_path / ("one" if name == "ab" else "a"))]) == 0
    res = {k: json.loads((tmp_path / k / "results.json").read_text()) for k in ("two", "one", "a")}
    assert res["two"]["controller"] == "ensemble of 2"
    named = ["eval", "--policy", str(tmp_path / "a.onnx"), "--name", "a, with spaces", *common,
             "--out", str(tmp_path / "named")]  # fmt: skip
    monkeypatch.setattr(sys, "argv", ["toolchain", *named])  # what the record is made from
    assert main(named) == 0
    command = json.loads((tmp_path / "named" / "results.json").read_text())["command"]
    assert shlex.split(command)[3:] == named  # the recorded line runs again as typed
    from toolchain.store import read_tracks

    track = {k: read_tracks(tmp_path / k)[0] for k in ("two", "one", "a")}
    assert np.array_equal(track["two"], track["one"]) and len(track["two"]) > 2
    assert not np.array_equal(track["two"], track["a"])
    assert res["two"]["per_trial"][0]["forward_cm_s"] == res["one"]["per_trial"][0]["forward_cm_s"]
    bad = onnx.load_from_string(b)
    bad.graph.input[0].name = "x"
    (tmp_path / "bad.onnx").write_bytes(bad.SerializeToString())
    capsys.readouterr()
    pair = ["--policy", str(tmp_path / "a.onnx"), "--policy", str(tmp_path / "bad.onnx")]
    with pytest.raises(SystemExit) as stop:  # refused when the arguments are parsed
        main(["eval", *pair, *common, "--out", str(tmp_path / "bad")])
    err = capsys.readouterr().err.strip()
    assert stop.value.code == 2 and len(err.splitlines()) == 1, err
    assert "--policy: " in err and "bad.onnx: not a policy ONNX" in err
    assert not (tmp_path / "bad").exists()


def test_eval_on_a_gentler_rough_says_so(tmp_path):
    from toolchain.gps.policy_net import PolicyNet, export_onnx

    (tmp_path / "p.onnx").write_bytes(export_onnx(PolicyNet()))
    out = tmp_path / "eval"
    args = ["eval", "--policy", str(tmp_path / "p.onnx"), "--terrain", "rough", "--rough-slope"]
    assert main([*args, "20", "--trials", "1", "--seconds", "1", "--workers", "1", "--no-progress",
                 "--out", str(out)]) == 0  # fmt: skip
    res = json.loads((out / "results.json").read_text())
    assert res["rough_slope_deg"] == 20.0 and res["terrain_seed"] == 0
    assert "mean facet slope 20 degrees" in (out / "table.md").read_text().splitlines()[0]


def test_eval_on_another_rough_field_records_it_and_refuses_a_bad_one(tmp_path, capsys):
    """``--rough-field GRID,CORR,FINE``: the trials run on that field (another mesh than the
    shipped one), the table and results.json say which; out-of-range or malformed values are
    one-line usage errors."""
    from sim.physics.terrain import make
    from toolchain.gps.policy_net import PolicyNet, export_onnx

    coarse = make("rough", 0, rough_field=(0.5, 0.8, 0.0))
    assert coarse.spacing_m == 0.5 and coarse.heights_m.shape != make("rough").heights_m.shape
    (tmp_path / "p.onnx").write_bytes(export_onnx(PolicyNet()))
    out = tmp_path / "eval"
    args = ["eval", "--policy", str(tmp_path / "p.onnx"), "--terrain", "rough", "--trials", "1",
            "--seconds", "1", "--workers", "1", "--no-progress"]  # fmt: skip
    assert main([*args, "--rough-field", "0.5,0.8,0", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["rough_field"] == {"spacing_m": 0.5, "correlation_m": 0.8, "fine_share": 0.0}
    assert "rough field on a 0.5 m grid, 0.8 m correlation" in (out / "table.md").read_text()
    for bad, why in (("0.5,0.8", "three numbers"), ("0.05,0.8,0", "grid spacing"),
                     ("0.5,0.3,0", "correlation length"), ("0.5,0.8,2", "share")):  # fmt: skip
        capsys.readouterr()
        with pytest.raises(SystemExit) as exc:
            main([*args, "--rough-field", bad, "--out", str(tmp_path / "bad")])
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and why in err[-1], err
    flat = [a if a != "rough" else "flat" for a in args]
    assert main([*flat, "--rough-field", "0.5,0.8,0", "--out", str(tmp_path / "flat")]) == 2
    assert "--rough-field needs --terrain rough" in capsys.readouterr().err


def test_knn_from_a_bundle_policy_rollouts(tmp_path, capsys):
    """``toolchain knn --bundle``: the classifier's rows come from that bundle policy's rollouts
    (issue 17); ``--quickstep`` and ``--bundle`` exclude each other."""
    from sim.physics.worldspec import WorldSpec
    from toolchain import knn
    from toolchain.cli import main

    out = tmp_path / "knn"
    argv = ["knn", "--bundle", "models/gps-sync-flat-normal", "--train-rollouts", "2"]
    argv += ["--test-rollouts", "1", "--seconds", "2", "--workers", "1", "--no-progress"]
    assert main([*argv, "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["onnx_equals_sklearn"] == rep["samples"] > 0
    # the rows differ from QuickStep's on the same seeds: they are the policy's own
    spec = BundlePolicy("models/gps-sync-flat-normal")
    x_p, _ = knn.collect_samples(WorldSpec(), None, [2_000_000], 20, 1, controller=spec)
    u = shipped.quickstep_shape()
    x_q, _ = knn.collect_samples(WorldSpec(), u, [2_000_000], 20, 1)
    assert x_p.shape == x_q.shape and not np.allclose(x_p, x_q)
    with pytest.raises(SystemExit):
        main([*argv, "--quickstep", shipped.quickstep_json(), "--out", str(out)])
    assert "not allowed with" in capsys.readouterr().err


def test_ctrl_c_on_eval_keeps_the_finished_trials_without_worker_tracebacks(tmp_path):
    """Issue 19: Ctrl-C (SIGINT to the whole process group, as a terminal sends it) used to
    print a traceback per worker and lose every finished trial."""
    import os
    import re
    import select
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "eval"
    proc = subprocess.Popen(
        [sys.executable, "-m", "toolchain", "eval", "--quickstep",
         shipped.quickstep_json(steered=True), "--trials", "40", "--seconds", "20",
         "--workers", "2", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
        # Ctrl-C as in a terminal, also when this suite runs as a background job (a shell
        # starts those with SIGINT ignored, and children inherit that)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    # read the progress bar until two trials are done, then Ctrl-C
    seen, t0 = b"", time.monotonic()
    while time.monotonic() - t0 < 300:
        if select.select([proc.stderr], [], [], 1.0)[0]:
            seen += os.read(proc.stderr.fileno(), 65536)
            done = [int(n) for n in re.findall(rb"(\d+)/40", seen)]
            if done and max(done) >= 2:
                break
    os.killpg(proc.pid, signal.SIGINT)
    stdout_b, stderr_b = proc.communicate(timeout=60)
    stdout, stderr = stdout_b.decode(), (seen + stderr_b).decode()
    assert proc.returncode == 130, stdout + stderr
    assert "Traceback" not in stderr, stderr
    res = json.loads((out / "results.json").read_text())
    assert 0 < res["trials"] < 40 and res["trials_asked"] == 40
    assert len(res["per_trial"]) == res["trials"] == len(res["seeds"])
    assert "interrupted after" in res["task"]


def test_eval_with_a_stall_kick_records_it_and_refuses_it_where_it_cannot_run(tmp_path, capsys):
    """``--stall-kick``: a constant neutral shape holds the robot on one face, so the rule must
    kick; the kicks and the rule are in the results; onboard sensing takes the bundle's rule."""
    q = tmp_path / "still.json"
    q.write_text(json.dumps({"u_bar_b": [0.5] * 24}))
    out = tmp_path / "eval"
    args = ["eval", "--quickstep", str(q), "--stall-kick", "1,0.5,45", "--trials", "1"]
    assert main([*args, "--seconds", "5", "--workers", "1", "--no-progress",
                 "--out", str(out)]) == 0  # fmt: skip
    res = json.loads((out / "results.json").read_text())
    assert res["per_trial"][0]["kicks"] >= 2
    assert res["summary"]["stall_kicks"]["mean"] >= 2
    head = (out / "table.md").read_text().splitlines()[0]
    assert "stall kick 45 degrees for 0.5 s after 1 s" in head
    capsys.readouterr()
    for bad, msg in [
        (["--stall-kick", "1,0.5"], "AFTER_S,KICK_S,ANGLE_DEG"),
        (["--stall-kick", "1,0.5,400"], "angle_deg 400.0 is outside"),
        (["--stall-kick", "1,0.5,45", "--bundle", "models/gps-sync-flat-normal",
          "--onboard-sensing"], "--stall-kick runs on the simulator's state"),
    ]:  # fmt: skip
        src = [] if "--bundle" in bad else ["--quickstep", str(q)]
        try:  # argparse exits; a usage error is returned
            code = main(["eval", *src, *bad, "--out", str(tmp_path / "x")])
        except SystemExit as exc:
            code = exc.code  # type: ignore[assignment]
        err = capsys.readouterr().err.strip()
        assert code == 2 and msg in err and len(err.splitlines()) == 1, err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["eval", "--policy", "README.md"], "README.md: not a policy ONNX"),
        (["bundle", "--policy", "README.md", "--classifier", "README.md", "--out", "x"],
         "not a policy ONNX"),
        (["eval", "--bundle", "configs"], "configs is no bundle: it has no manifest.json"),
    ],
)  # fmt: skip
def test_a_file_that_is_no_policy_or_bundle_is_refused_before_any_work(argv, message, capsys):
    """A wrong file is one line from the argument parser, not a worker's traceback later."""
    with pytest.raises(SystemExit) as stop:
        main([*argv, "--out", "/nonexistent/never-written"] if argv[0] == "eval" else argv)
    assert stop.value.code == 2 and message in capsys.readouterr().err
