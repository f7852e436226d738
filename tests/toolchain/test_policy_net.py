import numpy as np
import torch

from onboard.bundle import run_onnx
from toolchain.gps.policy_net import PolicyNet, TrainConfig, export_onnx, train


def test_mlp_learns_a_mapping_within_bounds_and_exports_with_parity():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(2000, 45)).astype(np.float32)
    w = rng.normal(scale=0.05, size=(45, 24))
    u = np.clip(0.5 + y @ w, 0.26, 0.74)
    torch.manual_seed(0)
    net = PolicyNet()
    net.set_normalisation(y)
    losses = train(net, y, u, cfg=TrainConfig(epochs=30))
    assert losses[-1] < 0.1 * losses[0], losses
    with torch.no_grad():
        out = net(torch.as_tensor(y)).numpy()
    assert out.min() >= 0.25 and out.max() <= 0.75
    onnx_out = run_onnx(export_onnx(net), y[:100])
    assert np.allclose(onnx_out, out[:100], atol=1e-5)


def test_warm_start_continues_and_precision_weighting_is_used():
    rng = np.random.default_rng(1)
    y = rng.normal(size=(500, 45)).astype(np.float32)
    u = np.full((500, 24), 0.6)
    net = PolicyNet()
    net.set_normalisation(y)
    first = train(net, y, u, cfg=TrainConfig(epochs=5))
    second = train(net, y, u, cfg=TrainConfig(epochs=5))
    assert second[0] < first[0], "warm start keeps what was learnt"
    lam = np.broadcast_to(np.eye(24) * 10.0, (500, 24, 24)).copy()
    weighted = train(PolicyNet(), y, u, lam, cfg=TrainConfig(epochs=1))
    assert weighted[0] > 0


def test_s_step_blend_moves_the_weights_part_way_and_keeps_the_normalisation():
    from toolchain.gps.config import GpsConfig
    from toolchain.gps.train import blend_weights

    torch.manual_seed(0)
    net = PolicyNet()
    net.set_normalisation(np.random.default_rng(2).normal(size=(50, 45)).astype(np.float32))
    before = {k: v.detach().clone() for k, v in net.named_parameters()}
    mean = net.obs_mean.clone()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    blend_weights(net, before, 0.25)
    for k, p in net.named_parameters():
        assert torch.allclose(p, before[k] + 0.25, atol=1e-6), k
    assert torch.equal(net.obs_mean, mean)
    for bad in (0.0, 1.5):
        try:
            GpsConfig(s_step_blend=bad)
        except ValueError as e:
            assert "s_step_blend" in str(e)
        else:
            raise AssertionError(bad)
