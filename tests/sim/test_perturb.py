"""Reality-gap perturbations (sim.physics.perturb, sim.physics.reality_gap; issue 17)."""

import math
import pickle

import numpy as np
import pytest

from sim.physics import kernel
from sim.physics import perturb as pt
from sim.physics.episode import Episode
from sim.physics.errors import ConfigError
from sim.physics.perturb import NOMINAL, Perturbation, parse_pair
from sim.physics.worldspec import WorldSpec
from tests import shipped

SEED = 5


def _episode(**scales: float):
    return WorldSpec(perturb=tuple(scales.items())).build()


def _roll(ep, seed: int = SEED, steps: int = 4, physics_steps: int | None = None):
    """Reset and a few steps of fixed random commands; the states and readings seen."""
    out = [ep.reset(seed)]
    rng = np.random.default_rng(1)
    for _ in range(steps):
        target = rng.uniform(0.6, 1.3, 24)
        if physics_steps is None:
            out.append(ep.step(target))
        else:  # the onboard-sensing evaluation's 5 sensor periods per control tick
            for _ in range(ep.cfg.substeps // physics_steps):
                out.append(ep.step(target, physics_steps=physics_steps))
    return out


def _same(a, b) -> bool:
    return all(
        np.array_equal(x.truth.node_pos_m, y.truth.node_pos_m)
        and np.array_equal(x.truth.rest_length_m, y.truth.rest_length_m)
        and np.array_equal(x.sensors.encoder_rad, y.sensors.encoder_rad)
        and np.array_equal(x.sensors.accel_m_s2, y.sensors.accel_m_s2)
        and np.array_equal(x.sensors.gyro_rad_s, y.sensors.gyro_rad_s)
        for x, y in zip(a, b, strict=True)
    )


def test_no_perturbation_is_bit_identical_to_none():
    plain = _roll(WorldSpec().build())
    zero = WorldSpec(perturb=Perturbation().pairs()).build()
    assert zero.perturb is None and zero.gap is None
    ep = Episode(zero.cfg, zero.terrain, perturb=Perturbation())
    assert ep.gap is None
    assert _same(plain, _roll(ep))


def test_a_perturbed_episode_is_deterministic_and_differs_between_seeds():
    every = {n: 1.0 for n in Perturbation.names()}
    a, b = _roll(_episode(**every)), _roll(_episode(**every))
    assert _same(a, b)
    ep = _episode(**every)
    ep.reset(SEED)
    m1 = ep.physics.skeleton.getBodyNode(0).getMass()
    ep.reset(SEED + 1)
    assert ep.physics.skeleton.getBodyNode(0).getMass() != m1
    assert not _same(a, _roll(WorldSpec().build()))


def test_the_scales_are_checked_and_the_table_covers_every_name():
    assert set(NOMINAL) == set(Perturbation.names())
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ConfigError, match="finite number >= 0"):
            Perturbation(mass=bad)
    with pytest.raises(ConfigError, match="unknown perturbation 'weight'"):
        Perturbation.from_pairs([("weight", 1.0)])
    with pytest.raises(ConfigError, match="given twice"):
        Perturbation.from_pairs([("mass", 1.0), ("mass", 2.0)])
    assert parse_pair("motor=2") == ("motor", 2.0)
    for bad in ("motor", "motor=x", "motor=-1", "motor=nan"):
        with pytest.raises(ConfigError):
            parse_pair(bad)
    p = Perturbation.from_pairs([("can_drop", 2), ("mass", 1)])
    assert p.pairs() == (("mass", 1.0), ("can_drop", 2.0)) and p.describe() == "mass=1, can_drop=2"
    spec = WorldSpec(perturb=p.pairs())
    assert pickle.loads(pickle.dumps(spec)) == spec


def test_physics_perturbations_change_the_world_within_their_size():
    ep = _episode(mass=1, friction=2, cable_stiffness=1, cable_damping=1)
    ep.reset(SEED)
    robot = ep.cfg.robot
    masses = np.array([ep.physics.skeleton.getBodyNode(k).getMass() for k in range(6)])
    f = masses / robot.bar.mass_kg
    assert np.all(np.abs(f - 1) <= pt.MASS_FRAC) and len(set(f)) == 6
    mu = ep.gap._surfaces[0].getFrictionCoeff()
    assert {a.getFrictionCoeff() for a in ep.gap._surfaces} == {mu}
    assert mu != robot.friction and abs(mu / robot.friction - 1) <= 2 * pt.FRICTION_FRAC
    k, c = ep.physics.params[kernel.P_K], ep.physics.params[kernel.P_C]
    assert k != robot.cable.stiffness_n_m and abs(k / robot.cable.stiffness_n_m - 1) <= 0.25
    assert c != robot.cable.damping_n_s_m and abs(c / robot.cable.damping_n_s_m - 1) <= 0.5


def test_sensor_perturbations_change_the_readings_not_the_robot():
    plain = WorldSpec().build()
    ep = _episode(sensor_noise=1, gyro_bias=1, imu_mount=1, spool=1)
    a, b = plain.reset(SEED), ep.reset(SEED)
    assert np.array_equal(a.truth.node_pos_m, b.truth.node_pos_m), "the same robot"
    sm, sm0 = ep.sensor_model, plain.sensor_model
    assert sm.noise.gyro_sigma_rad_s == pytest.approx(3 * sm0.noise.gyro_sigma_rad_s)
    assert sm.noise.gyro_bias_sigma_rad_s == sm0.noise.gyro_bias_sigma_rad_s
    extra = sm.gyro_bias - sm0.gyro_bias  # the same episode stream drew the nominal part
    assert 0.5 * pt.GYRO_BIAS_RAD_S < extra.std() < 2 * pt.GYRO_BIAS_RAD_S
    turn = np.einsum("mji,mjk->mik", sm0.mount, sm.mount)  # designed -> as mounted
    deg = np.degrees(np.arccos(np.clip((np.trace(turn, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert np.all(deg > 0) and np.all(deg < 2 * pt.IMU_MOUNT_DEG)
    true, nominal = sm.spools, ep.gap.assumed
    r = np.abs(true.radius_m / nominal.radius_m - 1)
    assert np.all(r > 0) and np.all(r <= pt.SPOOL_RADIUS_FRAC)
    assert np.all(np.abs(true.length_at_zero_m - nominal.length_at_zero_m) <= pt.SPOOL_OFFSET_M)
    # the commands go through the true spools: what the service believes it wound is exact
    target = np.full(24, 1.0)
    step = ep.step(target)
    assert not np.allclose(ep.physics.target_m, target)
    believed = nominal.rest_length(true.angle(ep.physics.target_m))
    assert np.allclose(believed, target, atol=1e-9)
    assert step.sensors.encoder_rad is not None


def test_motor_lag_slows_the_cables_toward_a_new_target():
    plain, ep = WorldSpec().build(), _episode(motor=1)
    moved = []
    for e in (plain, ep):
        s = e.reset(SEED)
        rest = s.truth.rest_length_m
        sign = np.where(rest < 1.2, 1.0, -1.0)  # away from the bounds, never into slack limits
        target = rest + 0.004 * sign  # half of what the rate allows in 0.1 s
        moved.append((e.step(target).truth.rest_length_m - rest) * sign)
    assert np.allclose(moved[0], 0.004)
    tau = ep.gap.tau_s
    assert np.all((tau >= 0.108) & (tau <= 0.158))
    expect = 0.004 * (1 - np.exp(-0.1 / tau))  # the lag's step response (well under the rate)
    assert np.all(moved[1] < 0.65 * moved[0]) and np.allclose(moved[1], expect, rtol=0.05)


def test_can_drop_holds_the_previous_target_one_frame_per_tick(monkeypatch):
    ep = _episode(can_drop=1 / pt.CAN_DROP_P)  # every frame lost
    s = ep.reset(SEED)
    held = ep.physics.target_m.copy()
    for _ in range(5):
        ep.step(np.full(24, 1.2), physics_steps=20)
    assert np.array_equal(ep.physics.target_m, held)
    assert ep.gap.frames == ep.gap.dropped == 1, "five sensor periods, one command frame"
    ep.step(np.full(24, 1.2), physics_steps=20)  # the next tick re-sends the same target
    assert ep.gap.frames == 2
    assert s.truth.rest_length_m is not None

    monkeypatch.setattr(pt, "CAN_DROP_P", 0.0)
    monkeypatch.setattr(pt, "CAN_LATE_P", 1.0)
    ep = _episode(can_drop=1)  # every frame one sensor period late
    ep.reset(SEED)
    held = ep.physics.target_m.copy()
    new = np.full(24, 1.2)
    ep.step(new, physics_steps=10)
    assert np.array_equal(ep.physics.target_m, held)
    ep.step(new, physics_steps=10)
    assert np.array_equal(ep.physics.target_m, held), "arrives at the end of 20 ms"
    ep.step(new, physics_steps=10)
    assert np.array_equal(ep.physics.target_m, new)
    assert ep.gap.late == 1


def test_can_drop_at_its_nominal_size_loses_some_ticks_only():
    ep = _episode(can_drop=2)
    steps = _roll(ep, steps=30, physics_steps=20)
    gap = ep.gap
    assert gap.frames == 30 and 0 < gap.dropped + gap.late < 15
    assert len(steps) == 1 + 30 * 5


# --- toolchain eval --perturb ------------------------------------------------------------------

EVAL = ["eval", "--quickstep", shipped.quickstep_json(), "--trials", "1", "--seconds", "1"]


def test_eval_help_lists_the_perturbations(capsys):
    from toolchain.cli import main

    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--perturb NAME=SCALE" in text
    assert all(name in text for name in Perturbation.names())


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("weight=1", "unknown perturbation 'weight'"),
        ("mass=-1", "finite number >= 0"),
        ("mass=nan", "finite number >= 0"),
        ("mass=x", "must be a number"),
        ("mass", "expected NAME=SCALE"),
    ],
)
def test_eval_refuses_a_bad_perturbation(tmp_path, capsys, value, message):
    from toolchain.cli import main

    with pytest.raises(SystemExit) as err:
        main([*EVAL, "--perturb", value, "--out", str(tmp_path / "x")])
    assert err.value.code == 2
    assert message in capsys.readouterr().err


def test_eval_records_the_perturbation(tmp_path, capsys):
    import json

    from toolchain.cli import main

    out = tmp_path / "x"
    twice = [*EVAL, "--perturb", "mass=1", "--perturb", "mass=2", "--out", str(out)]
    assert main(twice) == 2 and "given twice" in capsys.readouterr().err
    args = [*EVAL, "--perturb", "can_drop=1", "--perturb", "mass=0.5", "--workers", "1"]
    assert main([*args, "--no-progress", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["perturb"] == {"mass": 0.5, "can_drop": 1.0}
    assert "perturbed (mass=0.5, can_drop=1)" in res["task"]
    assert "perturbed (mass=0.5, can_drop=1)" in (out / "table.md").read_text()


def test_the_robustness_script_writes_its_table(tmp_path):
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("robustness", "scripts/robustness.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "rb"
    argv = ["--bundle", "models/quickstep-flat-normal", "--trials", "1", "--seconds", "1"]
    argv += ["--only", "can_drop", "--scales", "1,2", "--workers", "1", "--no-progress"]
    assert mod.main([*argv, "--out", str(out)]) == 0
    lines = (out / "table.md").read_text().splitlines()
    assert "| perturbation | scale | quickstep-flat-normal hits |" in lines[2]
    assert [ln.split("|")[1:3] for ln in lines[4:7]] == [
        [" none ", " 0 "],
        [" can_drop ", " 1 "],
        [" can_drop ", " 2 "],
    ]
    res = json.loads((out / "results.json").read_text())
    assert res["complete"] and res["sensing"] == "onboard" and len(res["rows"]) == 3
    assert res["command"].startswith("python scripts/robustness.py --bundle")
    # a bundle column added later: a second run over the same rows and seeds, merged
    out2 = tmp_path / "rb2"
    argv2 = [
        a if a != "models/quickstep-flat-normal" else "models/gps-sync-flat-normal" for a in argv
    ]
    assert mod.main([*argv2, "--out", str(out2)]) == 0
    assert mod.main(["merge", str(out), str(out2), "--out", str(tmp_path / "m")]) == 0
    merged = (tmp_path / "m" / "table.md").read_text().splitlines()
    assert "quickstep-flat-normal hits" in merged[2] and "gps-sync-flat-normal hits" in merged[2]
    assert merged[4].count("±") == 4  # two bundles x (hits, forward)
    m = json.loads((tmp_path / "m" / "results.json").read_text())
    assert len(m["command"]) == 2 and len(m["rows"]) == 3
    # runs over other rows are refused
    short = tmp_path / "rb3"
    assert (
        mod.main(
            [*argv2[:-7], "--only", "mass", "--workers", "1", "--no-progress", "--out", str(short)]
        )
        == 0
    )
    with pytest.raises(SystemExit, match="other rows"):
        mod.main(["merge", str(out), str(short), "--out", str(tmp_path / "m2")])


def test_a_simulator_config_error_is_the_schema_config_error():
    """One ConfigError family: a caller that catches onboard.schema.ConfigError catches the
    simulator's too (a bad --perturb name here)."""
    from onboard.schema import ConfigError as SchemaConfigError
    from sim.physics.errors import SimError

    with pytest.raises(SchemaConfigError) as err:
        parse_pair("no_such_perturbation=1")
    assert isinstance(err.value, ConfigError) and isinstance(err.value, SimError)
