"""toolchain.research.observability: how much of the C-step's change the policy's observation explains
(issue 18)."""

import json

import numpy as np
import pytest

from tests import shipped


def _script():
    from toolchain.research import observability

    return observability


def test_a_hidden_input_shows_as_the_gap_between_the_fits():
    obs = _script()
    rng = np.random.default_rng(0)
    x, z = rng.normal(size=(3000, 5)), rng.normal(size=(3000, 2))
    d = np.column_stack([np.sin(x[:, 0]) + z[:, 0], x[:, 1] * z[:, 1]])
    train = np.arange(3000) < 2400
    seen, _ = obs.explained(x, d, train, 0)
    full, _ = obs.explained(np.hstack([x, z]), d, train, 0)
    assert full > 0.8 and seen < 0.4  # what x cannot see is the gap


def test_the_support_tilt_is_the_bottom_triangles_upward_normal():
    obs = _script()
    flat = np.array([[0, 0, -1, 1, 0, -1, 0, 1, -1.0]])
    assert obs.support_tilt(flat) == pytest.approx(np.zeros((1, 2)))
    # the same triangle, nodes in the other order, on ground rising 45 degrees toward +x
    ramp = np.array([[0, 0, -1, 0, 1, -1, 1, 0, 0.0]])
    assert obs.support_tilt(ramp) == pytest.approx(np.array([[-np.sqrt(0.5), 0.0]]))


def test_the_script_runs_on_a_few_flat_rollouts(tmp_path, capsys):
    obs = _script()
    rc = obs.main(
        [
            "--config", "configs/ablation/fast-blend.toml",
            "--policy", str(shipped.policy()),
            "--rollouts", "5", "--steps", "30", "--workers", "1", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert rc == 0
    out = json.loads((tmp_path / "results.json").read_text())
    assert out["terrain"] == "flat" and out["points"] > 50 and 0 < out["held_out_points"]
    assert list(out["fits"]) == list(obs.FEATURES)
    for fit in out["fits"].values():
        assert fit["held_out_r2"] <= 1 and fit["train_r2"] <= 1
    assert "y + x-breve" in capsys.readouterr().out


def test_a_config_on_onboard_sensing_is_one_clear_line(capsys):
    obs = _script()
    with pytest.raises(SystemExit) as stop:
        obs.main(
            [
                "--config", "configs/gps-flat-normal-onboard.toml",
                "--policy", str(shipped.policy()),
            ]
        )  # fmt: skip
    assert stop.value.code == 2 and "true-state" in capsys.readouterr().err
