"""Continuous flow matching baseline (Lipman et al., 2023; rectified / linear path).

Path ``x_t = (1 - t)·x_0 + t·x_1`` with x_0 ~ N(0, I) and x_1 the normalized action chunk; the U-Net
regresses the velocity ``x_1 - x_0``; sampling integrates it with Euler steps (10 by default).

Continuing a plan (real-time chunking by inpainting, after Black et al., "Real-Time Execution of Action
Chunking Flow Policies", 2025): with a prefix (the actions of the steps that will have been executed while
the chunk is inferred, mask (B, T_p, D_a)), every Euler step first puts the frozen steps on their own path,
``x_t = (1 - t)·x_0 + t·a``, with the sample's own noise x_0, and the result takes them exactly. This is the
hard-mask form of RTC's inpainting: without its guidance term (a vector-Jacobian product per step) and its soft
mask over the steps after the frozen ones. Deploy uses it only when asked (``--switch prefix``).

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
    SUPPORTS_PREFIX = True
    PREFIX_BY_DEFAULT = False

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

    def sample(self, cond: Tensor, generator: torch.Generator | None = None, steps: int | None = None,
               prefix: tuple[Tensor, Tensor] | None = None, **kw) -> Tensor:
        """cond (B, cond_dim) -> actions (B, T_p, D_a) after ``steps`` Euler steps (default: config);
        ``prefix`` = (actions (B, T_p, D_a), mask (B, T_p, D_a) bool) inpaints the masked entries (module docstring)."""
        n = int(steps or self.steps)
        cache = self.net.encode_cond(cond)
        b = cond.shape[0]
        x0 = randn((b, self.shapes.T_p, self.shapes.action_dim), cond, generator)
        x = x0
        known, mask = (None, None) if prefix is None else (prefix[0].to(x0), prefix[1].to(x0.device, torch.bool))
        for i in range(n):
            if known is not None:
                x = torch.where(mask, (1.0 - i / n) * x0 + (i / n) * known, x)
            t = torch.full((b,), i / n, device=cond.device)
            x = x + self.net(x, t, cache) / n
        return x if known is None else torch.where(mask, known, x)

    def prefix_from_actions(self, actions: Tensor, known_steps: int) -> tuple[Tensor, Tensor]:
        """Prefix that continues ``actions`` (B, T_p, D_a, normalized, aligned with the new chunk) over its first
        ``known_steps`` steps: (actions, mask (B, T_p, D_a) bool, True on rows [0, known_steps))."""
        if not 0 <= known_steps <= self.shapes.T_p:
            raise TrainError(f"known_steps must lie in [0, {self.shapes.T_p}], got {known_steps}")
        mask = torch.zeros(actions.shape, dtype=torch.bool, device=actions.device)
        mask[:, :known_steps] = True
        return actions, mask
