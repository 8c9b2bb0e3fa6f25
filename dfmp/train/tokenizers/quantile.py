"""Quantile: V equal-count bins per action dimension, one token per scalar (K = T_p * D_a).

``fit`` sorts each dimension's n = N * T_p values and puts bin edge i halfway between the sorted
values at positions floor(i n / V) - 1 and floor(i n / V), so every bin holds floor(n / V) or
ceil(n / V) of the training values (exactly, when the values are distinct). A token decodes to
the mean of its bin's training values, which lies inside the bin, so encode(decode(tokens)) is
the identity. Tokens are time-major: token k = t * D_a + d. Bins are ordered, so label smoothing
(:meth:`soft_targets`) applies: a scalar's bin coordinate interpolates linearly between the bin means.
"""

from __future__ import annotations

import torch

from dfmp.train.tokenizers.base import Tokenizer, register_tokenizer


@register_tokenizer("quantile")
class QuantileTokenizer(Tokenizer):
    """Equal-count (quantile) bins per dimension; decodes to per-bin means."""

    ordinal = True

    def __init__(self, vocab_size: int, action_dim: int, horizon: int, seed: int = 0) -> None:
        super().__init__(vocab_size, action_dim, horizon, seed)
        # Interior edges (D_a, V - 1) and per-bin decode values (D_a, V), normalized units.
        self.register_buffer("edges", torch.linspace(-1, 1, vocab_size + 1)[1:-1].repeat(action_dim, 1))
        centres = torch.linspace(-1, 1, 2 * vocab_size + 1)[1::2]
        self.register_buffer("centres", centres.repeat(action_dim, 1))

    def tokens_per_chunk(self, horizon: int) -> int:
        return horizon * self.action_dim

    def token_steps(self) -> torch.Tensor:
        return torch.arange(self.num_tokens) // self.action_dim

    def _fit(self, actions: torch.Tensor) -> None:
        values = actions.reshape(-1, self.action_dim).T.contiguous()  # (D_a, n)
        n = values.shape[1]
        self._require_samples(n, "action values per dimension")
        ordered, _ = torch.sort(values, dim=1)
        starts = (torch.arange(self.vocab_size + 1, device=values.device) * n) // self.vocab_size  # (V + 1,)
        inner = starts[1:-1]
        self.edges.copy_(0.5 * (ordered[:, inner - 1] + ordered[:, inner]))
        csum = torch.nn.functional.pad(torch.cumsum(ordered.double(), dim=1), (1, 0))
        counts = (starts[1:] - starts[:-1]).double()
        self.centres.copy_(((csum[:, starts[1:]] - csum[:, starts[:-1]]) / counts).float())

    def _encode(self, actions: torch.Tensor) -> torch.Tensor:
        b = actions.shape[0]
        values = actions.reshape(-1, self.action_dim).T.contiguous()  # (D_a, B * T_p)
        idx = torch.searchsorted(self.edges, values, right=True)  # (D_a, B * T_p) in [0, V)
        return idx.T.reshape(b, -1)

    def _decode(self, tokens: torch.Tensor) -> torch.Tensor:
        idx = tokens.reshape(-1, self.action_dim).T  # (D_a, B * T_p)
        values = torch.gather(self.centres, 1, idx)
        return values.T.reshape(tokens.shape[0], self.horizon, self.action_dim)

    def _token_values(self) -> torch.Tensor:
        return self.centres.repeat(self.horizon, 1)  # (K, V), time-major

    def _decode_values(self, values: torch.Tensor) -> torch.Tensor:
        return values.reshape(values.shape[0], self.horizon, self.action_dim).float()

    def _bin_coordinate(self, actions: torch.Tensor) -> torch.Tensor:
        """u = j + (a - c_j) / (c_{j+1} - c_j) for c_j <= a < c_{j+1}, c = the (sorted) bin means; u = j at c_j."""
        b = actions.shape[0]
        values = actions.reshape(-1, self.action_dim).T.contiguous()  # (D_a, B * T_p)
        hi = torch.searchsorted(self.centres, values).clamp(1, self.vocab_size - 1)
        c_lo, c_hi = torch.gather(self.centres, 1, hi - 1), torch.gather(self.centres, 1, hi)
        frac = ((values - c_lo) / (c_hi - c_lo).clamp_min(1e-9)).clamp(0, 1)
        return ((hi - 1).to(values.dtype) + frac).T.reshape(b, self.horizon, self.action_dim)
