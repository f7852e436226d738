"""The policy network (paper Sec. 6.3): 4 hidden layers of 128 ReLU units, observation (layout v1,
45 values; v2 and v3, 47 and 57, ``docs/layout.md``) -> reduced rest-length targets (24, units
of b), with the input normalisation and the output squashing into the actuation bounds inside
the network, so the exported ONNX is the whole policy. S-step (Sec. 5): precision-weighted
regression onto the improved actions with Adam, warm-started from the previous iteration's
weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from onboard.constants import REST_MAX_B, REST_MIN_B
from onboard.robot.layout import ACT_DIM, OBS_DIM

HIDDEN = 128
LAYERS = 4


class PolicyNet(nn.Module):
    def __init__(self, obs_dim: int = OBS_DIM) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        # inputs added by ``widened`` whose normalisation the next S-step sets from its pairs
        self.fresh_inputs: list[int] = []
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        layers: list[nn.Module] = []
        width = obs_dim
        for _ in range(LAYERS):
            layers += [nn.Linear(width, HIDDEN), nn.ReLU()]
            width = HIDDEN
        layers.append(nn.Linear(width, ACT_DIM))
        self.body = nn.Sequential(*layers)

    obs_mean: torch.Tensor  # buffers (register_buffer), typed for the checker
    obs_std: torch.Tensor

    def set_normalisation(self, obs: np.ndarray, inputs: list[int] | None = None) -> None:
        """Fix the input normalisation from training observations ``[n, obs_dim]`` (of the
        ``inputs`` only, when given; those are no longer fresh)."""
        idx = list(range(self.obs_dim)) if inputs is None else list(inputs)
        mean = torch.as_tensor(obs[:, idx].mean(axis=0), dtype=torch.float32)
        std = torch.as_tensor(obs[:, idx].std(axis=0) + 1e-3, dtype=torch.float32)
        self.obs_mean[idx] = mean
        self.obs_std[idx] = std
        self.fresh_inputs = [i for i in self.fresh_inputs if i not in idx]

    @staticmethod
    def dim_of(state_dict: dict[str, torch.Tensor]) -> int:
        """The input size of a saved network (its ``obs_mean``)."""
        return int(state_dict["obs_mean"].shape[0])

    def widened(self, obs_dim: int) -> PolicyNet:
        """This network with inputs appended up to ``obs_dim``, their first-layer weights zero:
        the same function of the old inputs (a layout 1 policy starting a layout 2 or 3 run). The
        new inputs are ``fresh_inputs`` until an S-step normalises them."""
        if obs_dim < self.obs_dim:
            raise ValueError(f"cannot narrow a {self.obs_dim}-input network to {obs_dim}")
        out = PolicyNet(obs_dim)
        state = {k: v.clone() for k, v in self.state_dict().items()}
        extra = obs_dim - self.obs_dim
        first = "body.0.weight"
        state[first] = torch.cat([state[first], torch.zeros(HIDDEN, extra)], dim=1)
        state["obs_mean"] = torch.cat([state["obs_mean"], torch.zeros(extra)])
        state["obs_std"] = torch.cat([state["obs_std"], torch.ones(extra)])
        out.load_state_dict(state)
        out.fresh_inputs = list(range(self.obs_dim, obs_dim))
        return out

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        z = self.body((y - self.obs_mean) / self.obs_std)
        half = 0.5 * (REST_MAX_B - REST_MIN_B)
        return REST_MIN_B + half + half * torch.tanh(z)


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 50
    batch: int = 256
    lr: float = 1e-3
    seed: int = 0


def train(
    net: PolicyNet,
    obs: np.ndarray,
    target: np.ndarray,
    precision: np.ndarray | None = None,
    cfg: TrainConfig = TrainConfig(),
) -> list[float]:
    """S-step: minimise mean (u* - pi(y))^T Lambda (u* - pi(y)) over ``[n, 45]`` -> ``[n, 24]``.

    ``precision`` ``[n, 24, 24]`` (Sigma_pi^-1 of each improved action) or None (identity).
    Returns the loss of each epoch. Warm start: pass the previous iteration's ``net``.
    """
    g = torch.Generator().manual_seed(cfg.seed)
    y = torch.as_tensor(obs, dtype=torch.float32)
    u = torch.as_tensor(target, dtype=torch.float32)
    lam = None if precision is None else torch.as_tensor(precision, dtype=torch.float32)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    losses = []
    n = len(y)
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, generator=g)
        total = 0.0
        for i in range(0, n, cfg.batch):
            idx = perm[i : i + cfg.batch]
            err = net(y[idx]) - u[idx]
            if lam is None:
                loss = (err * err).sum(dim=1).mean()
            else:
                loss = torch.einsum("bi,bij,bj->b", err, lam[idx], err).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / n)
    return losses


def export_onnx(net: PolicyNet) -> bytes:
    """The whole policy as ONNX: input "y" [n, 45] (layouts 2 and 3: [n, 47], [n, 57]) float32,
    output "u" [n, 24]."""
    import io

    net.eval()
    buf = io.BytesIO()
    torch.onnx.export(
        net,
        (torch.zeros(1, net.obs_dim),),
        buf,  # type: ignore[arg-type]  # torch.onnx.export writes to a file-like object too
        input_names=["y"],
        output_names=["u"],
        dynamic_axes={"y": {0: "n"}, "u": {0: "n"}},
        opset_version=17,
        dynamo=False,
    )
    return buf.getvalue()
