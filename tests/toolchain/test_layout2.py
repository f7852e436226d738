"""Observation layout 2 (``docs/layout.md``: layout 1 plus the support tilt) through training:
a layout 1 network widened with zero weights is the same policy, the rollouts and the S-step's
pairs carry 47 inputs, and the controllers read the layout from the policy's input size."""

import dataclasses

import numpy as np
import pytest
import torch

from onboard.bundle import policy_layout, run_onnx
from sim.physics.worldspec import WorldSpec
from tests import shipped
from toolchain.controllers import OnnxPolicy, QuickStepShape
from toolchain.gps.config import GpsConfig
from toolchain.gps.cstep import CStepConfig
from toolchain.gps.policy_net import PolicyNet, export_onnx
from toolchain.gps.run import for_layout
from toolchain.gps.train import iteration, s_step


def _trained_v1() -> PolicyNet:
    torch.manual_seed(3)
    net = PolicyNet()
    net.set_normalisation(np.random.default_rng(0).normal(size=(100, 45)).astype(np.float32))
    return net


def test_a_widened_network_is_the_same_policy_whatever_the_new_inputs():
    net = _trained_v1()
    wide = for_layout(net, 2)
    assert wide.obs_dim == 47 and wide.fresh_inputs == [45, 46]
    y = np.random.default_rng(1).normal(size=(32, 45)).astype(np.float32)
    extra = np.random.default_rng(2).normal(size=(32, 2)).astype(np.float32)
    before = run_onnx(export_onnx(net), y)
    after = run_onnx(export_onnx(wide), np.hstack([y, 3.0 * extra]))
    assert np.allclose(before, after, atol=1e-6)
    assert for_layout(net, 1) is net
    for narrow in (1, 3):  # layout 2's inputs are not layout 3's first ones
        with pytest.raises(ValueError, match="starts from its own layout or from layout 1"):
            for_layout(wide, narrow)


def test_the_first_s_step_normalises_the_fresh_inputs_only():
    net = for_layout(_trained_v1(), 2)
    mean45 = net.obs_mean[:45].clone()
    rng = np.random.default_rng(3)
    y = np.hstack([rng.normal(size=(300, 45)), rng.normal(0.2, 0.05, size=(300, 2))])
    u = rng.uniform(0.3, 0.7, size=(300, 24))
    cfg = GpsConfig(epochs=1, observation_layout=2)
    net, _ = s_step(net, y.astype(np.float32), u, None, cfg, 0)
    assert net.fresh_inputs == []
    assert torch.equal(net.obs_mean[:45], mean45)
    assert net.obs_mean[45:].numpy() == pytest.approx([0.2, 0.2], abs=0.02)
    assert net.obs_std[45:].numpy() == pytest.approx([0.05, 0.05], abs=0.02)


def test_controllers_read_the_layout_from_the_policy_and_record_it():
    ep = WorldSpec().build()
    assert policy_layout(export_onnx(PolicyNet())) == 1
    wide = export_onnx(PolicyNet(47))
    assert policy_layout(wide) == 2
    with pytest.raises(ValueError, match="not a policy ONNX"):
        policy_layout(b"not onnx")
    from toolchain.gps.train import _collect

    r = _collect(ep, OnnxPolicy(wide), 5, 12)
    assert r.obs.shape == (12, 47)
    # the recorded tilt is the bottom face's, in the frame of each step
    from onboard.robot.layout import support_tilt
    from onboard.robot.remap import select

    h = select(r.node_pos[4], r.goal[4])
    assert r.obs[4, 45:] == pytest.approx(support_tilt(h, r.node_pos[4]), abs=1e-6)
    qs = QuickStepShape(np.full(24, 0.55), layout=2).build(ep)
    assert qs.layout == 2
    r3 = _collect(ep, QuickStepShape(np.full(24, 0.55), layout=3), 5, 3)
    assert r3.obs.shape == (3, 57)


def test_a_layout_2_iteration_from_quickstep_and_from_a_widened_network():
    cfg = GpsConfig(
        rollouts=3,
        steps=30,
        epochs=3,
        observation_layout=2,
        cstep=CStepConfig(t_sub=5, components=2, min_class_points=30),
    )
    net, m0 = iteration(WorldSpec(), None, 0, cfg, workers=1)
    assert net.obs_dim == 47 and m0["pairs"] > 50 and np.isfinite(m0["s_step_loss"])
    wide, m1 = iteration(WorldSpec(), for_layout(_trained_v1(), 2), 1, cfg, workers=1)
    assert wide.obs_dim == 47 and wide.fresh_inputs == [] and np.isfinite(m1["s_step_loss"])
    # the tilt inputs were trained: their first-layer weights are no longer zero
    assert float(wide.body[0].weight[:, 45:].detach().abs().sum()) > 0.0


def test_layout_2_is_refused_where_it_is_not_supported():
    with pytest.raises(ValueError, match="observation_layout must be one of"):
        GpsConfig(observation_layout=4)
    with pytest.raises(ValueError, match="runs on the true state with the symmetry"):
        GpsConfig(observation_layout=2, rollout_sensing="onboard")
    with pytest.raises(ValueError, match="runs on the true state with the symmetry"):
        dataclasses.replace(GpsConfig(symmetry=False), observation_layout=2)


def test_layout_3_is_the_c_steps_bottom3_state():
    from onboard.robot.layout import build_observation, extra_inputs
    from onboard.robot.remap import select
    from tests.onboard.states import B, random_state
    from toolchain.gps.reduce import reduced_state

    rng = np.random.default_rng(6)
    for _ in range(10):
        s = random_state(rng, 0.2)
        d = rng.normal(size=2)
        h = select(s.node_pos_m, d)
        extra = extra_inputs(3, h, s.node_pos_m, s.node_vel_m_s)
        y3 = build_observation(h, s.rest_length_m, s.bar_omega_rad_s, d, B, extra)
        assert y3.shape == (57,)
        x = reduced_state(s.node_pos_m, s.node_vel_m_s, h, "bottom3")
        assert np.allclose(y3[45:], x, atol=1e-5)


@pytest.mark.parametrize("layout", [2, 3])
def test_render_drives_a_layout_2_or_3_policy_as_the_toolchain_does(layout):
    """``sim.render --policy`` builds the layout the policy reads, step for step what an
    evaluation rollout (``OnnxPolicy(...).build``) does."""
    import argparse
    from pathlib import Path

    from sim.physics import terrain as T
    from sim.physics.episode import Episode
    from sim.physics.params import SimConfig
    from sim.render import _driver, record

    path = Path(shipped.layout_policy(layout))
    blob = path.read_bytes()
    assert policy_layout(blob) == layout
    tracks = []
    for how in ("render", "toolchain"):
        ep = Episode(SimConfig(), T.make("flat", seed=3))
        ep.reset(3)
        if how == "render":
            a = argparse.Namespace(bundle=None, policy=str(path), quickstep=None, seed=3)
            drive, _ = _driver(a, ep)
        else:
            ctrl = OnnxPolicy(blob).build(ep)

            def drive(step, ctrl=ctrl, ep=ep):
                return ctrl.decide(step, ep.goal_direction()).target_rest_m

        rec = record(ep, drive, seconds=1.0, every=5)
        tracks.append(np.array([f.node_pos_m for f in rec.frames]))
    assert np.array_equal(tracks[0], tracks[1])
