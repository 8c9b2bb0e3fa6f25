"""PerDimVQ: one token per scalar, a learned codebook per action dimension (K = T_p * D_a).

Unit = one time step; group d = dimension d with its own scalar encoder, codebook and decoder.
Tokens are time-major: token k = t * D_a + d. See :mod:`dfmp.train.tokenizers.vq`.
"""

from __future__ import annotations

import torch

from dfmp.train.tokenizers.base import register_tokenizer
from dfmp.train.tokenizers.vq import VQTokenizer


@register_tokenizer("perdimvq")
class PerDimVQTokenizer(VQTokenizer):
    """Per-dimension scalar VQ: (B, T_p, D_a) -> (B, T_p * D_a) tokens."""

    @property
    def groups(self) -> int:
        return self.action_dim

    @property
    def in_dim(self) -> int:
        return 1

    def units(self, horizon: int) -> int:
        return horizon

    def to_units(self, actions: torch.Tensor) -> torch.Tensor:
        return actions.unsqueeze(3)

    def from_units(self, units: torch.Tensor) -> torch.Tensor:
        return units.squeeze(3)
