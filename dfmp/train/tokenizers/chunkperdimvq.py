"""ChunkPerDimVQ: one token per action dimension's whole trajectory in the chunk (K = D_a).

Unit = the chunk; group d = dimension d's trajectory (T_p,) with its own encoder, codebook and
decoder. Needs at least V training chunks. See :mod:`dfmp.train.tokenizers.vq`.
"""

from __future__ import annotations

import torch

from dfmp.train.tokenizers.base import register_tokenizer
from dfmp.train.tokenizers.vq import VQTokenizer


@register_tokenizer("chunkperdimvq")
class ChunkPerDimVQTokenizer(VQTokenizer):
    """Per-dimension trajectory VQ: (B, T_p, D_a) -> (B, D_a) tokens."""

    @property
    def groups(self) -> int:
        return self.action_dim

    @property
    def in_dim(self) -> int:
        return self.horizon

    def units(self, horizon: int) -> int:
        return 1

    def to_units(self, actions: torch.Tensor) -> torch.Tensor:
        return actions.transpose(1, 2).unsqueeze(1)

    def from_units(self, units: torch.Tensor) -> torch.Tensor:
        return units.squeeze(1).transpose(1, 2)
