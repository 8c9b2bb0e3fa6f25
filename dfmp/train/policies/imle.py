"""IMLE policy baseline (Rana et al., 2025: rejection-sampling implicit maximum likelihood).

A generator ``G(z, obs)`` (the same U-Net, time input fixed at 0) maps noise z ~ N(0, I) of shape
(T_p, D_a) to an action chunk. Training draws ``imle_samples`` (20) latents per condition,
discards generated chunks whose RMS distance to the demonstration is below ``imle_epsilon``
(those already cover it), and pulls the nearest remaining one towards the demonstration.
Inference is one forward pass.

Config keys: ``unet``, ``obs_encoder``, ``imle_samples`` (20), ``imle_epsilon`` (0.03, normalized units).
"""

from __future__ import annotations

import torch
from torch import Tensor

from dfmp.train.errors import TrainError
from dfmp.train.networks.unet1d import unet_from_config
from dfmp.train.policies import register_policy
from dfmp.train.policies.base import Policy, PolicyShapes, randn


@register_policy("imle")
class ImlePolicy(Policy):
    """Rejection-sampling IMLE over normalized action chunks (B, T_p, D_a)."""

    CONFIG_KEYS = frozenset({"imle_samples", "imle_epsilon"})

    def __init__(self, shapes: PolicyShapes, config: dict) -> None:
        super().__init__(shapes, config)
        self.samples = int(self.config.get("imle_samples", 20))
        self.epsilon = float(self.config.get("imle_epsilon", 0.03))
        if self.samples < 1:
            raise TrainError(f"imle_samples must be >= 1, got {self.samples}")
        if self.epsilon < 0:
            raise TrainError(f"imle_epsilon must be >= 0, got {self.epsilon}")
        self.net = unet_from_config(shapes.action_dim, shapes.action_dim, self.cond_dim, self.config)

    def loss(self, cond: Tensor, action: Tensor) -> Tensor:
        b, m = action.shape[0], self.samples
        z = torch.randn((b * m, *action.shape[1:]), device=action.device)
        pred = self.net(z, torch.zeros(b * m, device=action.device), cond.repeat_interleave(m, dim=0)).float()
        sq = (pred.reshape(b, m, *action.shape[1:]) - action[:, None]).pow(2).mean(dim=(2, 3))  # (B, m)
        rejected = sq.detach().sqrt() < self.epsilon
        sq_kept = sq.masked_fill(rejected, float("inf"))
        nearest, _ = sq_kept.min(dim=1)
        valid = torch.isfinite(nearest)
        if not bool(valid.any()):
            return (pred * 0.0).sum()
        return nearest[valid].mean()

    def sample(self, cond: Tensor, generator: torch.Generator | None = None, **kw) -> Tensor:
        """cond (B, cond_dim) -> actions (B, T_p, D_a) in one forward pass."""
        b = cond.shape[0]
        z = randn((b, self.shapes.T_p, self.shapes.action_dim), cond, generator)
        return self.net(z, torch.zeros(b, device=cond.device), cond)
