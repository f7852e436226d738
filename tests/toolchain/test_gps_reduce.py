import numpy as np
import pytest

from sim.physics.worldspec import WorldSpec
from toolchain.controllers import quickstep
from toolchain.gps.reduce import SUBSPACES, reduce_rollouts
from toolchain.rollout import collect


@pytest.fixture(scope="module")
def rollouts():
    ep = WorldSpec().build()
    u = np.full(24, 0.55)
    u[:6] = 0.4
    return [collect(ep, quickstep(u, 1.94), seed=s, steps=40) for s in (1, 2)]


def test_samples_have_the_documented_shapes_and_classes(rollouts):
    s = reduce_rollouts(rollouts, "bottom3")
    n = sum(r.steps for r in rollouts)
    assert s.x.shape == (n, 3 + 9) and s.x_next.shape == (n, 12) and s.u.shape == (n, 24)
    assert set(np.unique(s.xi)) <= {0, 1, 2, 3}
    assert np.all(np.isfinite(s.x)) and np.allclose(np.linalg.norm(s.goal, axis=1), 1.0)
    # the bottom triangle's nodes sit below the CoM in the reduced frame
    assert np.all(s.x[:, 3:].reshape(n, 3, 3)[:, :, 2] < 0)
    # where the frame is kept, x' of step t is x of step t + 1
    kept = np.flatnonzero((s.xi % 2 == 0) & (s.step < rollouts[0].steps - 1) & (s.rollout == 0))
    assert len(kept) > 0
    assert np.allclose(s.x_next[kept], s.x[kept + 1])


def test_all_subspaces(rollouts):
    dims = {
        "bottom3": 12,
        "lower6": 21,
        "all12": 39,
        "bottom3+vel": 21,
        "lower6+vel": 39,
        "all12+vel": 75,
        "bottom3+rest": 36,
        "all12+rest": 63,
        "bottom3+ground": 21,
        "bottom3+rest+ground": 45,
    }
    flat = WorldSpec().ground().height
    for sub in SUBSPACES:
        assert reduce_rollouts(rollouts[:1], sub, ground=flat).x.shape[1] == dims[sub]
    with pytest.raises(ValueError):
        reduce_rollouts(rollouts, "cables")


def test_the_rest_subspace_appends_the_rest_lengths_in_the_frames_cable_order(rollouts):
    from onboard.robot.remap import reduce_cables, restore_cables, select
    from toolchain.gps.reduce import reduced_state

    r = rollouts[0]
    s = reduce_rollouts(rollouts[:1], "bottom3+rest")
    plain = reduce_rollouts(rollouts[:1], "bottom3")
    assert np.array_equal(s.x[:, :12], plain.x) and np.array_equal(s.x_next[:, :12], plain.x_next)
    for t in (0, 17, r.steps - 1):
        h = select(r.node_pos[t], r.goal[t])
        # each slot holds the rest length of the physical cable that slot's action commands
        phys = reduce_cables(np.arange(24), h)  # the physical cable of each slot
        assert np.array_equal(restore_cables(s.u[t], h)[phys], s.u[t])
        assert np.allclose(s.x[t, 12:], r.rest[t][phys] / 1.94)
    with pytest.raises(ValueError, match="rest lengths"):
        reduced_state(r.node_pos[0], r.node_vel[0], h, "bottom3+rest")


def test_symmetry_off_ablation_keeps_the_applied_physical_actions(rollouts):
    from onboard.robot.layout import action_to_rest_lengths
    from onboard.robot.remap import select
    from toolchain.controllers import unreduced_frame

    s = reduce_rollouts(rollouts, "bottom3", symmetry=False, behaviour_symmetric=True)
    r = rollouts[0]
    for t in (0, 17, 39):
        h_sym = select(r.node_pos[t], r.goal[t])
        h_id = unreduced_frame(r.node_pos[t])
        assert np.allclose(
            action_to_rest_lengths(s.u[t], h_id, 1.94),
            action_to_rest_lengths(r.action[t], h_sym, 1.94),
        )
        assert np.allclose(s.obs[t][1:25], r.rest[t] / 1.94)  # physical cable order
        assert np.allclose(s.goal[t], r.goal[t] / np.linalg.norm(r.goal[t]))  # world axes
    # the CoM speed is frame-independent
    sym = reduce_rollouts(rollouts, "bottom3")
    assert np.allclose(np.linalg.norm(s.x[:, :3], axis=1), np.linalg.norm(sym.x[:, :3], axis=1))


def test_the_ground_subspace_appends_the_heights_under_a_grid_in_the_vehicle_frame(rollouts):
    from onboard.robot.remap import select
    from toolchain.gps.reduce import GROUND_GRID_B, ground_heights, reduced_state

    r = rollouts[0]
    asked: list[np.ndarray] = []

    def ramp(x, y):  # a plane rising along world x and falling along y
        asked.append(np.stack([x, y], axis=1))
        return 0.3 * x - 0.1 * y + 0.05

    for t in (0, 17, r.steps - 1):
        q = r.node_pos[t]
        h = select(q, r.goal[t])
        asked.clear()
        got = ground_heights(q, h, ramp, 1.94)
        com = q.mean(axis=0)
        world = np.concatenate([asked[0], np.full((9, 1), com[2])], axis=1)
        # each point asked lies at its grid place in the vehicle frame, level with the CoM
        assert np.allclose((world - com) @ h.A.T, np.c_[GROUND_GRID_B * 1.94, np.zeros(9)])
        assert np.allclose(got, 0.3 * world[:, 0] - 0.1 * world[:, 1] + 0.05 - com[2])
        # the grid's centre is under the CoM, and the ramp's heights differ across it
        assert got[4] == pytest.approx(0.3 * com[0] - 0.1 * com[1] + 0.05 - com[2])
        assert np.ptp(got) > 0.1
        x = reduced_state(q, r.node_vel[t], h, "bottom3+ground", ground=ramp)
        assert np.array_equal(x[:12], reduced_state(q, r.node_vel[t], h, "bottom3"))
        assert np.allclose(x[12:], got)
    s = reduce_rollouts(rollouts[:1], "bottom3+rest+ground", ground=ramp)
    rest = reduce_rollouts(rollouts[:1], "bottom3+rest")
    assert np.array_equal(s.x[:, :36], rest.x) and np.array_equal(s.x_next[:, :36], rest.x_next)
    with pytest.raises(ValueError, match="terrain"):
        reduced_state(r.node_pos[0], r.node_vel[0], h, "bottom3+ground")


def test_a_worlds_ground_is_the_terrain_its_episodes_run_on():
    from sim.physics.terrain import rough

    spec = WorldSpec(terrain="rough", terrain_seed=3, rough_slope_deg=25.0)
    want = rough(seed=3, mean_slope_deg=25.0)
    assert np.array_equal(spec.ground().heights_m, want.heights_m)
    assert spec.ground().origin_m == want.origin_m
    assert WorldSpec().ground().heights_m is None  # flat
