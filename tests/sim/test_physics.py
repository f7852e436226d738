"""Simulator behaviour (issue 3): settling, cable law, actuator limits, determinism, failure."""

import numpy as np
import pytest

from onboard.robot import neutral_nodes
from sim.physics.episode import Episode
from sim.physics.errors import ConfigError, SimulationDiverged
from sim.physics.params import FAST, NORMAL, SimConfig
from sim.physics.terrain import flat
from sim.physics.world import Physics, generalized_from_nodes

B = 1.94


def test_settles_from_neutral_on_flat_without_sinking():
    cfg = SimConfig()
    ph = Physics(cfg, flat())
    q = neutral_nodes(B)
    q[:, 2] += -q[:, 2].min() + cfg.robot.bar.endcap_radius_m + 0.05
    ph.set_state(
        generalized_from_nodes(q), np.zeros(36), np.full(24, cfg.robot.neutral_rest_length_m)
    )
    radius = cfg.robot.bar.endcap_radius_m
    deepest = 0.0
    for _ in range(300):  # 3 s, checked every 10 ms
        ph.step(ph.rest_m, substeps=10)
        x, _ = ph.nodes()
        deepest = max(deepest, float(np.max(radius - x[:, 2])))
        assert np.all(ph.tension_n >= 0.0)
    assert deepest < 0.02, f"an end cap went {deepest * 100:.1f} cm into the ground"
    _, v = ph.nodes()
    assert np.abs(v).max() < 0.05, "should come to rest"
    # pretension of the neutral shape
    assert np.isclose(np.median(ph.tension_n), cfg.robot.cable.pretension_n, rtol=0.15)


@pytest.mark.parametrize("system", [NORMAL, FAST], ids=["normal", "fast"])
def test_rate_limit_bounds_and_tension_sign(system):
    cfg = SimConfig(system=system)
    ep = Episode(cfg, flat())
    ep.reset(seed=5)
    rng = np.random.default_rng(0)
    lo, hi = cfg.robot.rest_bounds_m
    prev = ep.physics.rest_m.copy()
    max_step = system.rate_m_s * cfg.control_dt_s + 1e-12
    for i in range(150):
        cmd = rng.uniform(-0.5, 3.0, 24) if i % 10 == 0 else cmd  # noqa: F821 - set on i == 0
        s = ep.step(cmd)
        rest = s.truth.rest_length_m
        assert np.all(rest >= lo - 1e-12) and np.all(rest <= hi + 1e-12)
        assert np.all(np.abs(rest - prev) <= max_step)
        assert np.all(s.truth.tension_n >= 0.0)
        prev = rest
    # with long enough, a reachable target is reached
    target = np.full(24, 0.6 * B)
    for _ in range(80):
        s = ep.step(target)
    assert np.allclose(s.truth.rest_length_m[s.truth.tension_n < 1400], 0.6 * B, atol=1e-9)


def test_max_tension_guard_refuses_to_pull_further():
    cfg = SimConfig(system=FAST)
    ep = Episode(cfg, flat())
    ep.reset(seed=2)
    for _ in range(60):
        s = ep.step(np.full(24, 0.25 * B))  # everything as short as allowed: tensions climb
    limit = cfg.robot.cable.max_tension_n
    assert s.truth.tension_n.max() < 1.2 * limit
    assert np.any(s.truth.rest_length_m > 0.25 * B + 1e-6), "guard should stop some cables short"


def test_same_seed_same_trajectory():
    def run() -> np.ndarray:
        ep = Episode(SimConfig(), flat())
        ep.reset(seed=11)
        rng = np.random.default_rng(4)
        out = []
        for _ in range(30):
            s = ep.step(rng.uniform(0.3, 0.7, 24) * B)
            out.append(
                np.concatenate(
                    [
                        s.truth.node_pos_m.ravel(),
                        s.sensors.accel_m_s2.ravel(),
                        s.sensors.encoder_rad,
                    ]
                )
            )
        return np.array(out)

    a, b = run(), run()
    assert np.array_equal(a, b)


def test_blow_up_raises_instead_of_hanging():
    ph = Physics(SimConfig(), flat())
    q = neutral_nodes(B)
    q[:, 2] += 1.0
    gvel = np.zeros(36)
    gvel[3] = 1e4  # absurd velocity
    ph.set_state(generalized_from_nodes(q), gvel, np.full(24, 1.1))
    with pytest.raises(SimulationDiverged):
        ph.step(ph.rest_m)
    ph.set_state(generalized_from_nodes(q), np.zeros(36), np.full(24, 1.1))
    with pytest.raises(ConfigError):
        ph.step(np.full(24, np.nan))
    gnan = generalized_from_nodes(q)
    gnan[0] = np.nan
    with pytest.raises(ConfigError):
        ph.set_state(gnan, np.zeros(36), np.full(24, 1.1))


def test_config_validation():
    with pytest.raises(ConfigError):
        SimConfig(physics_dt_s=0.003, control_dt_s=0.1)
    with pytest.raises(ConfigError):
        SimConfig(collision_detector="fcl")
