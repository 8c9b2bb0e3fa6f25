"""VQ-VAE: one token per time step, a learned codebook over whole action vectors (K = T_p).

Unit = one action vector (D_a,); see :mod:`dfmp.train.tokenizers.vq` for training.
"""

from __future__ import annotations

import torch

from dfmp.train.tokenizers.base import register_tokenizer
from dfmp.train.tokenizers.vq import VQTokenizer


@register_tokenizer("vqvae")
class VQVAETokenizer(VQTokenizer):
    """Per-step VQ-VAE: (B, T_p, D_a) -> (B, T_p) tokens."""

    @property
    def groups(self) -> int:
        return 1

    @property
    def in_dim(self) -> int:
        return self.action_dim

    def units(self, horizon: int) -> int:
        return horizon

    def to_units(self, actions: torch.Tensor) -> torch.Tensor:
        return actions.unsqueeze(2)

    def from_units(self, units: torch.Tensor) -> torch.Tensor:
        return units.squeeze(2)
