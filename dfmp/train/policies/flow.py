"""Continuous flow matching baseline (Lipman et al., 2023; rectified / linear path).

Path ``x_t = (1 - t)·x_0 + t·x_1`` with x_0 ~ N(0, I) and x_1 the normalized action chunk; the U-Net
regresses the velocity ``x_1 - x_0``; sampling integrates it with Euler steps (10 by default).

Config keys: ``unet``, ``obs_encoder``, ``flow_steps`` (10).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from dfmp.train.errors import TrainError
from dfmp.train.networks.unet1d import unet_from_config
from dfmp.train.policies import register_policy
from dfmp.train.policies.base import Policy, PolicyShapes, randn


@register_policy("flow")
class FlowPolicy(Policy):
    """Continuous flow matching over normalized action chunks (B, T_p, D_a)."""

    CONFIG_KEYS = frozenset({"flow_steps"})

    def __init__(self, shapes: PolicyShapes, config: dict) -> None:
        super().__init__(shapes, config)
        self.steps = int(self.config.get("flow_steps", 10))
        if self.steps < 1:
            raise TrainError(f"flow_steps must be >= 1, got {self.steps}")
        self.net = unet_from_config(shapes.action_dim, shapes.action_dim, self.cond_dim, self.config)

    def loss(self, cond: Tensor, action: Tensor) -> Tensor:
        x0 = torch.randn_like(action)
        t = torch.rand(action.shape[0], device=action.device)
        xt = (1.0 - t[:, None, None]) * x0 + t[:, None, None] * action
        return F.mse_loss(self.net(xt, t, cond).float(), action - x0)

    def sample(self, cond: Tensor, generator: torch.Generator | None = None, steps: int | None = None, **kw) -> Tensor:
        """cond (B, cond_dim) -> actions (B, T_p, D_a) after ``steps`` Euler steps (default: config)."""
        n = int(steps or self.steps)
        cache = self.net.encode_cond(cond)
        b = cond.shape[0]
        x = randn((b, self.shapes.T_p, self.shapes.action_dim), cond, generator)
        for i in range(n):
            t = torch.full((b,), i / n, device=cond.device)
            x = x + self.net(x, t, cache) / n
        return x
