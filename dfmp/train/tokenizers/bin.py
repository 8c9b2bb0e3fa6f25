"""Bin: V uniform bins per action dimension, one token per scalar (K = T_p * D_a).

The range of each dimension is the data's [min, max] (normalized actions lie in [-1, 1]); a
token decodes to its bin's centre, so the round-trip error is at most half a bin width,
(max - min) / (2 V). Tokens are laid out time-major: token k = t * D_a + d.
"""

from __future__ import annotations

import torch

from dfmp.train.tokenizers.base import Tokenizer, register_tokenizer

_MIN_WIDTH = 1e-6
"""A constant dimension gets this range so that its bins stay well defined."""


@register_tokenizer("bin")
class BinTokenizer(Tokenizer):
    """Uniform per-dimension bins over the fitted [low, high] of each dimension."""

    ordinal = True

    def __init__(self, vocab_size: int, action_dim: int, horizon: int, seed: int = 0) -> None:
        super().__init__(vocab_size, action_dim, horizon, seed)
        self.register_buffer("low", -torch.ones(action_dim))
        self.register_buffer("high", torch.ones(action_dim))

    def tokens_per_chunk(self, horizon: int) -> int:
        return horizon * self.action_dim

    def token_steps(self) -> torch.Tensor:
        return torch.arange(self.num_tokens) // self.action_dim

    @property
    def bin_width(self) -> torch.Tensor:
        """(D_a,) width of one bin in normalized action units."""
        return (self.high - self.low) / self.vocab_size

    def _fit(self, actions: torch.Tensor) -> None:
        low = actions.amin(dim=(0, 1))
        high = actions.amax(dim=(0, 1))
        high = torch.maximum(high, low + _MIN_WIDTH)
        self.low.copy_(low)
        self.high.copy_(high)

    def _encode(self, actions: torch.Tensor) -> torch.Tensor:
        idx = torch.floor((actions - self.low) / self.bin_width).long().clamp_(0, self.vocab_size - 1)
        return idx.reshape(actions.shape[0], -1)

    def _decode(self, tokens: torch.Tensor) -> torch.Tensor:
        idx = tokens.reshape(tokens.shape[0], self.horizon, self.action_dim).float()
        return self.low + (idx + 0.5) * self.bin_width

    def _token_values(self) -> torch.Tensor:
        j = torch.arange(self.vocab_size, device=self.low.device, dtype=self.low.dtype)
        per_dim = self.low[:, None] + (j + 0.5) * self.bin_width[:, None]  # (D_a, V)
        return per_dim.repeat(self.horizon, 1)  # (K, V), time-major

    def _decode_values(self, values: torch.Tensor) -> torch.Tensor:
        return values.reshape(values.shape[0], self.horizon, self.action_dim).float()

    def _bin_coordinate(self, actions: torch.Tensor) -> torch.Tensor:
        """u = (a - low) / width - 1/2: bin j's centre sits at u = j."""
        return (actions - self.low) / self.bin_width - 0.5
