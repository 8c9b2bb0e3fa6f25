"""ChunkVQ: one token per action chunk, a learned codebook over whole chunks (K = 1).

Unit = the flattened chunk (T_p * D_a,). Needs at least V training chunks. See
:mod:`dfmp.train.tokenizers.vq`.
"""

from __future__ import annotations

import torch

from dfmp.train.tokenizers.base import register_tokenizer
from dfmp.train.tokenizers.vq import VQTokenizer


@register_tokenizer("chunkvq")
class ChunkVQTokenizer(VQTokenizer):
    """Whole-chunk VQ: (B, T_p, D_a) -> (B, 1) tokens."""

    @property
    def groups(self) -> int:
        return 1

    @property
    def in_dim(self) -> int:
        return self.horizon * self.action_dim

    def units(self, horizon: int) -> int:
        return 1

    def to_units(self, actions: torch.Tensor) -> torch.Tensor:
        return actions.reshape(actions.shape[0], 1, 1, -1)

    def from_units(self, units: torch.Tensor) -> torch.Tensor:
        return units.reshape(units.shape[0], self.horizon, self.action_dim)
