import numpy as np

from onboard.constants import REST_MAX_B, REST_MIN_B
from onboard.robot import ACT_DIM, LAYOUT_VERSION, OBS_DIM, build_observation, select
from onboard.robot.layout import OBS_SLICES, action_to_rest_lengths
from onboard.robot.remap import reduce_bar_pseudovectors, reduce_cables
from onboard.robot.topology import DELTA
from tests.onboard.states import B, random_state


def test_dimensions():
    assert LAYOUT_VERSION == 1
    assert OBS_DIM == 45 and ACT_DIM == 24
    covered = np.zeros(OBS_DIM, dtype=int)
    for sl in OBS_SLICES.values():
        covered[sl] += 1
    assert np.all(covered == 1)


def test_observation_content():
    rng = np.random.default_rng(0)
    for _ in range(50):
        s = random_state(rng, 0.2)
        d = rng.normal(size=2)
        h = select(s.node_pos_m, d)
        y = build_observation(h, s.rest_length_m, s.bar_omega_rad_s, d, B)
        assert y.dtype == np.float32 and y.shape == (OBS_DIM,)
        assert y[0] == (1.0 if h.face_type == DELTA else 0.0)
        assert np.allclose(y[OBS_SLICES["rest_length_b"]], reduce_cables(s.rest_length_m, h) / B)
        w = reduce_bar_pseudovectors(s.bar_omega_rad_s, h).ravel()
        assert np.allclose(y[OBS_SLICES["bar_omega_rad_s"]], w, atol=1e-6)
        c, sn = y[OBS_SLICES["waypoint_dir"]]
        assert np.isclose(np.arctan2(sn, c), h.track(d), atol=1e-6)


def test_action_is_clipped_to_bounds():
    rng = np.random.default_rng(1)
    s = random_state(rng, 0.1)
    h = select(s.node_pos_m, np.array([1.0, 0.0]))
    u = rng.uniform(-1, 2, size=24)
    out = action_to_rest_lengths(u, h, B)
    assert np.all(out >= REST_MIN_B * B - 1e-12) and np.all(out <= REST_MAX_B * B + 1e-12)
