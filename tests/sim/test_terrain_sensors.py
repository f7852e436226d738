import numpy as np
import pytest

from onboard.spool import SpoolParams
from sim.physics import terrain as T
from sim.physics.episode import Episode
from sim.physics.params import SimConfig
from sim.physics.sensors import NoiseParams


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rough_statistics_match_the_paper(seed):
    s = T.rough(seed).facet_slopes_deg()
    assert abs(s.mean() - 44.0) <= 5.0 and abs(s.std() - 16.0) <= 5.0, (s.mean(), s.std())


def test_rough_feature_heights_are_robot_scale():
    t = T.rough(0)
    h = t.heights_m
    # height changes over one bar length: typically about b/2, rarely above b
    step = int(round(1.94 / t.spacing_m))
    d = np.abs(h[step:, :] - h[:-step, :]).ravel()
    assert 0.35 * 1.94 < np.median(d) * 2 < 1.5 * 1.94
    assert np.percentile(d, 99) < 1.5 * 1.94


def test_a_gentler_rough_is_the_same_field_scaled_down():
    full, gentle = T.rough(0), T.make("rough", 0, rough_slope_deg=20.0)
    assert abs(gentle.facet_slopes_deg().mean() - 20.0) < 0.01
    ratio = gentle.heights_m.std() / full.heights_m.std()
    assert 0.2 < ratio < 0.6 and np.allclose(gentle.heights_m, full.heights_m * ratio, atol=1e-9)
    with pytest.raises(ValueError, match="mean facet slope"):
        T.rough(0, mean_slope_deg=0.0)


def test_ascent_incline_and_height_lookup():
    t = T.ascent(25.0, seed=0)
    x = np.linspace(2, 20, 50)
    z = t.height(x, np.zeros_like(x))
    slope = np.degrees(np.arctan(np.polyfit(x, z, 1)[0]))
    assert abs(slope - 25.0) < 1.0
    assert np.all(np.abs(t.height(np.array([-3.0, -1.0]), np.zeros(2))) < 0.2)


def test_height_matches_grid_nodes():
    t = T.rough(3)
    i, j = 17, 40
    x = t.origin_m[0] + i * t.spacing_m
    y = t.origin_m[1] + j * t.spacing_m
    assert np.isclose(t.height(x, y), t.heights_m[i, j])


@pytest.mark.parametrize("kind", ["rough", "ascent"])
def test_random_commands_60s_without_blowing_up(kind):
    ep = Episode(SimConfig(), T.make(kind, seed=4, slope_deg=25.0))
    ep.reset(seed=4)
    rng = np.random.default_rng(1)
    for i in range(600):
        if i % 10 == 0:
            cmd = rng.uniform(0.25, 0.75, 24) * 1.94
        s = ep.step(cmd)
    assert np.all(np.isfinite(s.truth.node_pos_m))
    ground = ep.terrain.height(s.truth.node_pos_m[:, 0], s.truth.node_pos_m[:, 1])
    assert np.all(s.truth.node_pos_m[:, 2] - ground > -0.1), "fell through the terrain"


def test_sensors_at_rest_read_gravity_and_spool_angle():
    spools = SpoolParams.nominal().perturbed(np.random.default_rng(0))
    ep = Episode(SimConfig(), T.flat(), spools=spools, noise=NoiseParams.none())
    ep.reset(seed=1)
    for _ in range(10):
        s = ep.step(ep.physics.rest_m.copy())
    acc = s.sensors.accel_m_s2
    assert np.allclose(np.linalg.norm(acc, axis=1), 9.8, atol=0.1)
    rots = ep.physics.bar_rotations()
    from sim.physics.sensors import module_mounts

    bar, _, mount = module_mounts()
    up_in_module = np.einsum("mji,j->mi", rots[bar] @ mount, [0, 0, 9.8])
    assert np.allclose(acc, up_in_module, atol=0.1)
    assert np.allclose(spools.rest_length(s.sensors.encoder_rad), s.truth.rest_length_m, atol=1e-9)
    assert np.allclose(s.sensors.gyro_rad_s, 0.0, atol=0.05)


def test_spool_model_round_trip_and_layering():
    sp = SpoolParams.nominal()
    th = np.linspace(0, 100, 24)
    assert np.allclose(sp.angle(sp.rest_length(th)), th)
    r = sp.rate_m_per_rad(th)
    assert r[-1] > r[0] * 1.1, "layering should raise the effective radius"
    with pytest.raises(ValueError):
        SpoolParams(np.zeros(24), np.zeros(24), np.ones(24))


@pytest.mark.parametrize("face", [0, 7, 13])
def test_a_robot_put_down_on_a_face_rests_on_it(face):
    ep = Episode(SimConfig(), T.flat())
    neutral = np.full(24, ep.cfg.robot.neutral_rest_length_m)
    s = ep.reset(seed=face, face=face, start_rest_m=neutral)
    assert s.truth.bottom_face == face


def test_mounting_errors_turn_each_module_reading_by_its_own_rotation():
    from sim.physics.sensors import mount_errors

    err = mount_errors(np.random.default_rng(2), 180.0, 3.0)
    angles = np.degrees(np.arccos(np.clip((np.trace(err, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angles.max() > 90 and np.allclose(np.einsum("mij,mkj->mik", err, err), np.eye(3))
    a = Episode(SimConfig(), T.flat(), noise=NoiseParams.none())
    b = Episode(SimConfig(), T.flat(), noise=NoiseParams.none(), mount_error=err)
    fa, fb = a.reset(seed=3).sensors, b.reset(seed=3).sensors
    # the module as mounted reads the designed frame's vector turned by err^T
    assert np.allclose(fb.accel_m_s2, np.einsum("mji,mj->mi", err, fa.accel_m_s2), atol=1e-9)
    assert np.allclose(fb.encoder_rad, fa.encoder_rad)


def test_fusion_with_the_imu_mountings_reads_the_bars_as_designed():
    from onboard.sensing import Fusion, SensorTable
    from sim.physics.sensors import mount_errors

    err = mount_errors(np.random.default_rng(2), 180.0, 3.0)
    a = Episode(SimConfig(), T.flat(), noise=NoiseParams.none())
    b = Episode(SimConfig(), T.flat(), noise=NoiseParams.none(), mount_error=err)
    fa, fb = a.reset(seed=3).sensors, b.reset(seed=3).sensors

    def fused(frame, fusion):
        t = SensorTable()
        t.accel[:], t.gyro[:] = frame.accel_m_s2, frame.gyro_rad_s
        return fusion.fuse(t)

    spools = SpoolParams.nominal()
    truth = fused(fa, Fusion(spools)).bar_up_body  # designed mounting, read as designed
    wrong = fused(fb, Fusion(spools)).bar_up_body  # as mounted, read as designed
    right = fused(fb, Fusion(spools, np.transpose(err, (0, 2, 1)))).bar_up_body
    ang = lambda u, v: np.degrees(np.arccos(np.clip(np.sum(u * v, axis=1), -1, 1)))  # noqa: E731
    assert ang(right, truth).max() < 1e-6
    assert ang(wrong, truth).max() > 30


def test_the_ascent_task_puts_six_waypoints_up_the_slope():
    """Sec. 7.3's task (our reading, sim.physics.waypoints): the robot starts before the foot of the
    slope; six waypoints from the foot up (+x), b/2 apart, each within b/4 of the start's y."""
    from sim.physics.waypoints import WaypointConfig

    b = 1.94
    ep = Episode(
        SimConfig(), T.ascent(25.0, seed=0), waypoints=WaypointConfig(uphill_timeout_s=1.0)
    )
    step = ep.reset(seed=5, uphill=True)
    pts = ep.tracker.points
    assert pts.shape == (6, 2) and step.truth.com_m[0] < -1.5
    np.testing.assert_allclose(pts[:, 0], np.arange(6) * b / 2)
    assert np.all(np.abs(pts[:, 1] - step.truth.com_m[1]) <= b / 4)
    assert len(set(pts[:, 1].round(6))) == 6  # offsets drawn, not one line
    for _ in range(25):  # 2.5 s, the robot at rest 2.5 m away: the 1 s timeouts miss two
        ep.step(np.full(24, 0.56 * b))
    assert ep.tracker.misses == 2 and ep.tracker.hits == 0 and not ep.tracker.finished


def test_a_reset_on_ascent_runs_the_ascent_task_unless_asked_otherwise():
    """One rule for training, evaluation and rendering: ``Episode.reset`` without ``uphill``
    runs the terrain's own task, the six uphill waypoints on Ascent; a constant heading still
    gets its straight line, and ``uphill=False`` the meander. Off Ascent nothing changes."""
    ep = Episode(SimConfig(), T.ascent(25.0, seed=0))
    ep.reset(seed=5)
    own = ep.tracker.points.copy()
    ep.reset(seed=5, uphill=True)
    np.testing.assert_array_equal(own, ep.tracker.points)  # the default is the Ascent task
    ep.reset(seed=5, constant_heading=True, heading_rad=0.0)
    line = ep.tracker.points
    assert len(line) != 6 and np.allclose(line[:, 1], line[0, 1])  # straight along +x
    ep.reset(seed=5, uphill=False)
    assert len(ep.tracker.points) != 6  # the meander
    flat = Episode(SimConfig(), T.flat())
    flat.reset(seed=5)
    meander = flat.tracker.points.copy()
    flat.reset(seed=5, uphill=False)
    np.testing.assert_array_equal(meander, flat.tracker.points)


def test_a_reset_that_blows_up_on_rough_places_the_robot_again():
    """Issue 18: seed 10,000,024 (the 25th rollout of a Rough/Fast training's first iteration)
    drops the robot where forming its start shape blows the state up (50 m/s); the reset draws
    the next placement from the same generator instead of failing the whole iteration, so the
    same seed gives the same start again."""
    from sim.physics.params import system

    ep = Episode(SimConfig(system=system("fast")), T.rough(0))
    first = ep.reset(10_000_024)
    assert ep.reset_retries == 1 and np.all(np.isfinite(first.truth.node_pos_m))
    again = ep.reset(10_000_024)
    assert ep.reset_retries == 2
    np.testing.assert_array_equal(again.truth.node_pos_m, first.truth.node_pos_m)


@pytest.mark.parametrize("kind", ["rough", "ascent"])
def test_a_reset_on_a_mesh_does_not_depend_on_what_the_episode_did_before(kind):
    """Issue 18: Bullet's contact manifolds outlived a reset, so on the Rough mesh the same seed
    started 6 cm elsewhere after another trial than in a fresh episode (Flat was unaffected).
    Workers reuse their episodes, so results depended on which worker ran which trial."""
    from sim.physics.params import system

    def fresh():
        return Episode(SimConfig(system=system("fast")), T.make(kind, seed=0, slope_deg=25.0))

    want = fresh().reset(10_000_001).truth.node_pos_m
    ep = fresh()
    ep.reset(10_000_005)
    for _ in range(20):
        ep.step(np.full(24, 0.6 * 1.94))
    np.testing.assert_array_equal(ep.reset(10_000_001).truth.node_pos_m, want)


def _bar_depth_m(ep: Episode) -> float:
    """How far the deepest point of any bar (its axis, every 5 cm) lies under the ground."""
    from sim.physics.episode import bar_axis_points

    pts = bar_axis_points(ep.physics.nodes()[0], ep.cfg.robot.b)
    return float(np.max(ep.terrain.height(pts[:, 0], pts[:, 1]) - pts[:, 2]))


def test_a_bar_does_not_pass_through_a_rough_hill():
    """Issue 18: with the end caps alone in contact, the robot's reset on Rough seed 0 left a
    bar 38 cm deep inside a hill, and in Rough rollouts bars stayed under the ground for most
    steps, anchoring the robot. The tubes' capsules keep every bar above it."""
    from sim.physics.params import BarParams, RobotParams

    old = Episode(SimConfig(robot=RobotParams(bar=BarParams(tube_radius_m=0.0))), T.rough(0))
    old.reset(seed=0)
    assert _bar_depth_m(old) > 0.2  # the old model: end caps only
    ep = Episode(SimConfig(), T.rough(0))
    ep.reset(seed=0)
    rng = np.random.default_rng(1)
    depth = [_bar_depth_m(ep)]
    for i in range(30):
        if i % 10 == 0:
            cmd = rng.uniform(0.35, 0.7, 24) * 1.94
        ep.step(cmd)
        depth.append(_bar_depth_m(ep))
    tube = ep.cfg.robot.bar.tube_radius_m
    assert max(depth) < -0.5 * tube, max(depth)  # the axis stays about a tube radius above


def test_a_bounded_meander_turns_back_at_the_edge_and_is_unchanged_before_it():
    """Issue 18: the Rough mesh is 40 m square and half the meanders from its centre leave it
    within 26 waypoints (the paper's Rough/Fast gets 25.8 hits), so a good policy would roll off
    the mesh (a trial that ends "diverged"). A bounded path mirrors off the box instead; until
    its first mirrored leg it is the unbounded path, draw for draw."""
    from sim.physics.waypoints import meandering_path

    b, box = 1.94, (-17.0, 17.0, -17.0, 17.0)
    left = 0
    for seed in range(200):
        free = meandering_path(np.zeros(2), b, np.random.default_rng(seed))
        kept = meandering_path(np.zeros(2), b, np.random.default_rng(seed), bounds=box)
        assert np.all(np.abs(kept) <= 17.0)
        np.testing.assert_allclose(np.hypot(*np.diff(kept, axis=0).T), b / 2)  # legs b/2
        out = np.flatnonzero(np.abs(free).max(axis=1) > 17.0)
        if len(out):
            left += 1
            np.testing.assert_array_equal(kept[: out[0]], free[: out[0]])
            assert not np.allclose(kept[out[0]], free[out[0]])
        else:
            np.testing.assert_array_equal(kept, free)
    assert left > 150  # the case is common, not a corner


def test_a_reset_on_rough_keeps_the_meander_on_the_mesh_and_flat_unbounded():
    from sim.physics.waypoints import WaypointConfig

    cfg = SimConfig()
    ep = Episode(cfg, T.rough(0, mean_slope_deg=1.0))
    ep.reset(seed=4_000_000)
    x0, x1, y0, y1 = ep.terrain.extent_m
    m = WaypointConfig().edge_margin_b * cfg.robot.b
    pts = ep.tracker.points
    assert pts[:, 0].min() >= x0 + m and pts[:, 0].max() <= x1 - m
    assert pts[:, 1].min() >= y0 + m and pts[:, 1].max() <= y1 - m
    flat = Episode(cfg, T.flat())
    flat.reset(seed=4_000_000)
    assert np.abs(flat.tracker.points).max() > x1  # Flat's path is the paper's meander


def test_a_bounded_meander_that_starts_outside_its_box_heads_in_and_stays():
    """On Ascent the start line (x = -2.5 m) lies outside the meander's box (1.5 b inside the
    mesh's edge at x = -5 m): the path must not be mirrored away from the box."""
    from sim.physics.waypoints import meandering_path

    box = (-2.1, 27.1, -7.1, 7.1)
    for seed in range(50):
        pts = meandering_path(np.array([-2.5, 0.0]), 1.94, np.random.default_rng(seed), bounds=box)
        first_in = int(np.argmax(pts[:, 0] >= box[0]))
        assert first_in <= 2 and np.all(pts[first_in:, 0] >= box[0])
        assert np.all(np.abs(pts[:, 1]) <= 7.1) and pts[:, 0].max() <= 27.1
