"""KD-Tree: one token per time step in joint action space (K = T_p), V = 2^depth leaves.

``fit`` splits the n = N * T_p action vectors (D_a,) recursively at the median of the node's
widest dimension, depth = log2(V) times, giving exactly V leaves whose sizes differ by at most
one (when values are distinct). The split of node i is stored in heap order (children 2i + 1 and
2i + 2); a vector goes right when ``x[split_dim] >= split_value``. A token decodes to its leaf's
mean, which lies inside the leaf's box, so encode(decode(tokens)) is the identity.
"""

from __future__ import annotations

import torch

from dfmp.train.errors import TokenizerError
from dfmp.train.tokenizers.base import Tokenizer, register_tokenizer


@register_tokenizer("kdtree")
class KDTreeTokenizer(Tokenizer):
    """Balanced median-split KD-tree over per-step action vectors; V must be a power of two."""

    def __init__(self, vocab_size: int, action_dim: int, horizon: int, seed: int = 0) -> None:
        super().__init__(vocab_size, action_dim, horizon, seed)
        if self.vocab_size & (self.vocab_size - 1):
            raise TokenizerError(f"kdtree: vocab_size must be a power of two (2, 4, ..., 1024), got {vocab_size}")
        self.depth = self.vocab_size.bit_length() - 1
        self.register_buffer("split_dim", torch.zeros(self.vocab_size - 1, dtype=torch.long))
        self.register_buffer("split_value", torch.zeros(self.vocab_size - 1))
        self.register_buffer("leaf_mean", torch.zeros(self.vocab_size, action_dim))

    def tokens_per_chunk(self, horizon: int) -> int:
        return horizon

    def token_steps(self) -> torch.Tensor:
        return torch.arange(self.horizon)

    def _fit(self, actions: torch.Tensor) -> None:
        points = actions.reshape(-1, self.action_dim)
        self._require_samples(points.shape[0], "action vectors (N * T_p)")
        members = [torch.arange(points.shape[0], device=points.device)]  # per node of the current level
        for level in range(self.depth):
            first = (1 << level) - 1
            children: list[torch.Tensor] = []
            for j, idx in enumerate(members):
                pts = points[idx]
                dim = int(torch.argmax(pts.amax(0) - pts.amin(0)))
                values, order = torch.sort(pts[:, dim])
                half = idx.shape[0] // 2
                self.split_dim[first + j] = dim
                self.split_value[first + j] = 0.5 * (values[half - 1] + values[half])
                children += [idx[order[:half]], idx[order[half:]]]
            members = children
        self.leaf_mean.copy_(torch.stack([points[idx].mean(0) for idx in members]))

    def _encode(self, actions: torch.Tensor) -> torch.Tensor:
        x = actions.reshape(-1, self.action_dim)
        node = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
        rows = torch.arange(x.shape[0], device=x.device)
        for _ in range(self.depth):
            right = x[rows, self.split_dim[node]] >= self.split_value[node]
            node = 2 * node + 1 + right.long()
        return (node - (self.vocab_size - 1)).reshape(actions.shape[0], self.horizon)

    def _decode(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.leaf_mean[tokens]
