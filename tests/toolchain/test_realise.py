"""toolchain.research.realise: the C-step's improved controllers run in the simulator from restored states."""

import json

import numpy as np
import pytest

from sim.physics.errors import ConfigError
from sim.physics.worldspec import WorldSpec
from tests import shipped
from toolchain.research.realise import main
from toolchain.research.realise_runs import CONTROLLERS


def test_a_restored_state_replays_the_recorded_actions_exactly_and_every_controller_runs(tmp_path):
    rc = main(
        [
            "--config", "configs/ablation/fast-blend.toml",
            "--policy", str(shipped.policy()),
            "--rollouts", "3", "--steps", "30", "--points", "4", "--workers", "1",
            "--step-kl", "3", "1", "--components", "4", "1", "--s-step", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert rc == 0
    out = json.loads((tmp_path / "results.json").read_text())
    assert out["variants"][0]["points"] == 4
    # on Flat a restore puts back everything the next steps depend on: the same actions give the
    # recorded trajectory's cost (the method's check; a lost rest length or velocity breaks it)
    assert out["variants"][0]["replay_abs_diff"]["mean"] < 1e-6
    assert out["variants"][0]["recorded"]["mean"] > 0
    v = out["variants"][0]
    assert v["forward"]["replay"]["mean"] == pytest.approx(v["recorded_forward"]["mean"], abs=1e-9)
    for kind in CONTROLLERS:  # "fitted" too: the S-step ran
        assert np.isfinite(v["realised"][kind]["mean"]) and np.isfinite(v["forward"][kind]["mean"])
    # every (KL step, components) pair's C-step ran from the same start points
    got = [(v["step_kl"], v["components"]) for v in out["variants"]]
    assert got == [(3.0, 4), (3.0, 1), (1.0, 4), (1.0, 1)]
    a, b = out["variants"][:2]
    assert all(v["recorded"] == a["recorded"] for v in out["variants"])
    assert a["replay_abs_diff"] == b["replay_abs_diff"]
    # the components reach the local models' prior: one Gaussian per class predicts otherwise
    assert a["predicted_sampling"]["mean"] != b["predicted_sampling"]["mean"]
    assert out["command"].startswith("python -m toolchain.research.realise --config")


def test_each_t_sub_is_a_c_step_over_its_own_sub_trajectories(tmp_path):
    rc = main(
        [
            "--config", "configs/ablation/fast-blend.toml",
            "--policy", str(shipped.policy()),
            "--rollouts", "3", "--steps", "30", "--points", "4", "--workers", "1",
            "--t-sub", "10", "4", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert rc == 0
    a, b = json.loads((tmp_path / "results.json").read_text())["variants"]
    assert (a["t_sub"], b["t_sub"]) == (10, 4)
    # the recorded actions' cost is a mean over each variant's own sub-trajectories
    assert a["recorded"] != b["recorded"]
    assert a["replay_abs_diff"]["mean"] < 1e-6 and b["replay_abs_diff"]["mean"] < 1e-6


def test_restore_refuses_a_snapshot_of_the_wrong_size():
    ep = WorldSpec().build()
    state = ep.physics.snapshot()
    ep.physics.restore(state)
    with pytest.raises(ConfigError):
        ep.physics.restore(state[:-1])
    bad = state.copy()
    bad[0] = np.nan
    with pytest.raises(ConfigError):
        ep.physics.restore(bad)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--config", "nope.toml", "--policy", str(shipped.policy())], "no such file"),
        (["--config", "configs/gps-flat-normal-onboard.toml", "--policy", str(shipped.policy())], "true-state"),
        (["--config", "configs/ablation/fast-blend.toml", "--policy", str(shipped.policy()), "--points", "0"], "--points: must be in [1, 1e+06]"),
        (["--config", "configs/ablation/rough44-tilt.toml", "--policy", shipped.layout_policy(2)], "observation layout 1 runs only"),
        (["--config", "configs/ablation/fast-blend.toml", "--policy", str(shipped.policy()), "--t-sub", "0"], "--t-sub"),
        (["--config", "configs/ablation/fast-blend.toml", "--policy", "run:no-such-run@2"], "does not exist"),
        (["--config", "configs/ablation/fast-blend.toml", "--policy", "run:x@"], "run:ID@ITERATION"),
    ],
)  # fmt: skip
def test_bad_arguments_are_one_clear_line(args, message, capsys):
    with pytest.raises(SystemExit) as stop:
        main(args)
    assert stop.value.code == 2 and message in capsys.readouterr().err


def test_a_ground_aware_c_step_runs_on_rough(tmp_path):
    """``+ground``: the improved controllers read the ground's heights from the simulator's
    terrain, the C-step from the run's world; on Rough a replay still gives the recorded cost."""
    rc = main(
        [
            "--config", "configs/ablation/rough44-fast.toml",
            "--policy", str(shipped.policy()),
            "--rollouts", "2", "--steps", "25", "--points", "3", "--workers", "1",
            "--subspace", "bottom3+ground", "--t-sub", "5", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert rc == 0
    (v,) = json.loads((tmp_path / "results.json").read_text())["variants"]
    assert v["subspace"] == "bottom3+ground" and v["points"] == 3
    assert v["replay_abs_diff"]["mean"] < 0.01
    for kind in ("improved", "improved-mean", "policy"):
        assert np.isfinite(v["realised"][kind]["mean"])
