"""Shared machinery of the four vector-quantized tokenizers (VQ-VAE, PerDimVQ, ChunkVQ, ChunkPerDimVQ).

Each VQ tokenizer cuts an action chunk (B, T_p, D_a) into U units of G groups with ``in_dim``
numbers each, (B, U, G, in_dim); every group g has its own small MLP encoder, codebook of V
latent codes (V, L) and MLP decoder. A unit-group is one token, so K = U * G:

    ============== === ===== ========== ===============================
    tokenizer       U    G    in_dim     one token is
    ============== === ===== ========== ===============================
    vqvae           T_p  1    D_a        one time step, all dimensions
    perdimvq        T_p  D_a  1          one scalar
    chunkvq         1    1    T_p * D_a  the whole chunk
    chunkperdimvq   1    D_a  T_p        one dimension's trajectory
    ============== === ===== ========== ===============================

``fit`` trains encoder, codebook and decoder together for ``steps`` Adam steps on CPU (seeded
with a ``torch.Generator``): reconstruction MSE with the straight-through estimator, plus the
codebook and commitment terms of van den Oord et al. (beta = 0.25). The codebook starts at the
encodings of V distinct training units, and codes unused for ``restart_every`` steps are moved to
random encodings from the current batch. The latent size L defaults to 8 for whole-vector units
(vqvae, chunkvq) and 4 for per-dimension groups. After ``fit`` the weights are frozen
(``requires_grad=False``) so that a policy's optimizer leaves them alone.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from typing import Any

import torch
from torch import nn

from dfmp.train.errors import TokenizerError
from dfmp.train.tokenizers.base import Tokenizer, _positive_int


class GroupedLinear(nn.Module):
    """G independent linear maps: (N, G, in) -> (N, G, out), weights (G, in, out)."""

    def __init__(self, groups: int, in_dim: int, out_dim: int, generator: torch.Generator) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter((torch.rand(groups, in_dim, out_dim, generator=generator) * 2 - 1) * bound)
        self.bias = nn.Parameter((torch.rand(groups, out_dim, generator=generator) * 2 - 1) * bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("ngi,gio->ngo", x, self.weight) + self.bias


def grouped_mlp(groups: int, dims: list[int], generator: torch.Generator) -> nn.Sequential:
    """A per-group MLP through ``dims`` with GELU between layers."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        layers.append(GroupedLinear(groups, a, b, generator))
        if i < len(dims) - 2:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


class VQTokenizer(Tokenizer):
    """Base of the VQ tokenizers; subclasses define ``groups``, ``in_dim`` and the unit layout."""

    def __init__(
        self,
        vocab_size: int,
        action_dim: int,
        horizon: int,
        seed: int = 0,
        steps: int = 400,
        batch_size: int = 256,
        hidden: int = 64,
        latent_dim: int | None = None,
        lr: float = 3e-3,
        beta: float = 0.25,
        restart_every: int = 50,
    ) -> None:
        super().__init__(vocab_size, action_dim, horizon, seed)
        self.steps = _positive_int(steps, "steps", minimum=0)
        self.batch_size = _positive_int(batch_size, "batch_size")
        self.hidden = _positive_int(hidden, "hidden")
        # Per-dimension groups code low-dimensional units; whole vectors / chunks get more room.
        self.latent_dim = _positive_int(latent_dim if latent_dim is not None else (4 if self.groups > 1 else 8),
                                        "latent_dim")
        self.restart_every = _positive_int(restart_every, "restart_every")
        if not (lr > 0 and math.isfinite(lr)):
            raise TokenizerError(f"lr must be a positive finite float, got {lr!r}")
        if not (0 <= beta and math.isfinite(beta)):
            raise TokenizerError(f"beta must be a finite float >= 0, got {beta!r}")
        self.lr, self.beta = float(lr), float(beta)
        self.loss_history: list[float] = []
        """Reconstruction MSE of each training batch during the last ``fit`` (normalized units)."""
        g = torch.Generator().manual_seed(self.seed)
        groups, in_dim, hid, lat = self.groups, self.in_dim, self.hidden, self.latent_dim
        self.encoder = grouped_mlp(groups, [in_dim, hid, hid, lat], g)
        self.decoder = grouped_mlp(groups, [lat, hid, hid, in_dim], g)
        self.codebook = nn.Parameter(torch.randn(groups, self.vocab_size, lat, generator=g))
        self.requires_grad_(False)

    # --- the unit layout of each subclass --------------------------------------------------------
    @property
    @abstractmethod
    def groups(self) -> int:
        """G, groups per unit (each with its own encoder, codebook, decoder)."""

    @property
    @abstractmethod
    def in_dim(self) -> int:
        """Numbers per unit-group."""

    @abstractmethod
    def to_units(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, T_p, D_a) -> (B, U, G, in_dim)."""

    @abstractmethod
    def from_units(self, units: torch.Tensor) -> torch.Tensor:
        """(B, U, G, in_dim) -> (B, T_p, D_a)."""

    @abstractmethod
    def units(self, horizon: int) -> int:
        """U, units per chunk of ``horizon`` actions."""

    def tokens_per_chunk(self, horizon: int) -> int:
        return self.units(horizon) * self.groups

    def token_steps(self) -> torch.Tensor:
        if self.units(self.horizon) == self.horizon:  # one unit per time step
            return torch.arange(self.num_tokens) // self.groups
        return torch.full((self.num_tokens,), -1, dtype=torch.long)

    def _extra_config(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "batch_size": self.batch_size,
            "hidden": self.hidden,
            "latent_dim": self.latent_dim,
            "lr": self.lr,
            "beta": self.beta,
            "restart_every": self.restart_every,
        }

    # --- quantization ----------------------------------------------------------------------------
    def _nearest(self, z: torch.Tensor) -> torch.Tensor:
        """Index of the nearest code per group: z (N, G, L) -> (N, G) int64."""
        # |z - c|^2 = |z|^2 - 2 z.c + |c|^2, per group.
        cross = torch.einsum("ngl,gvl->ngv", z, self.codebook)
        dist = (self.codebook**2).sum(-1).unsqueeze(0) - 2 * cross
        return dist.argmin(-1)

    def _lookup(self, idx: torch.Tensor) -> torch.Tensor:
        """Codes for indices (N, G) -> (N, G, L)."""
        groups = torch.arange(self.groups, device=idx.device).expand_as(idx)
        return self.codebook[groups, idx]

    def reconstruct_units(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Forward pass with straight-through quantization: x (N, G, in) -> (x_hat, z, z_q)."""
        z = self.encoder(x)
        z_q = self._lookup(self._nearest(z))
        x_hat = self.decoder(z + (z_q - z).detach())
        return x_hat, z, z_q

    def _fit(self, actions: torch.Tensor) -> None:
        units = self.to_units(actions)
        x = units.reshape(-1, self.groups, self.in_dim)
        n = x.shape[0]
        self._require_samples(n, "training units (chunks, steps or values, see the VQ table)")
        g = torch.Generator(device=x.device).manual_seed(self.seed)
        self.requires_grad_(True)
        try:
            with torch.no_grad():
                init = x[torch.randperm(n, generator=g, device=x.device)[: self.vocab_size]]
                self.codebook.copy_(self.encoder(init).transpose(0, 1))
            opt = torch.optim.Adam(self.parameters(), lr=self.lr)
            used = torch.zeros(self.groups, self.vocab_size, dtype=torch.bool, device=x.device)
            self.loss_history = []
            for step in range(self.steps):
                batch = x[torch.randint(n, (min(self.batch_size, n),), generator=g, device=x.device)]
                z = self.encoder(batch)
                idx = self._nearest(z)
                z_q = self._lookup(idx)
                x_hat = self.decoder(z + (z_q - z).detach())
                recon = torch.mean((x_hat - batch) ** 2)
                loss = recon + torch.mean((z_q - z.detach()) ** 2) + self.beta * torch.mean((z - z_q.detach()) ** 2)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                self.loss_history.append(float(recon.detach()))
                used.scatter_(1, idx.T, True)
                if (step + 1) % self.restart_every == 0 and step + 1 < self.steps:
                    self._restart_dead_codes(used, z.detach(), g)
                    used.zero_()
        finally:
            self.requires_grad_(False)
            for p in self.parameters():
                p.grad = None

    @torch.no_grad()
    def _restart_dead_codes(self, used: torch.Tensor, z: torch.Tensor, g: torch.Generator) -> None:
        """Move codes unused since the last restart onto random encodings z (N, G, L) of the batch."""
        for grp in range(self.groups):
            dead = (~used[grp]).nonzero().squeeze(1)
            if dead.numel():
                pick = torch.randint(z.shape[0], (dead.numel(),), generator=g, device=z.device)
                self.codebook[grp, dead] = z[pick, grp]

    def _encode(self, actions: torch.Tensor) -> torch.Tensor:
        units = self.to_units(actions)
        b, u = units.shape[:2]
        idx = self._nearest(self.encoder(units.reshape(b * u, self.groups, self.in_dim)))
        return idx.reshape(b, u * self.groups)

    def _decode(self, tokens: torch.Tensor) -> torch.Tensor:
        b = tokens.shape[0]
        idx = tokens.reshape(-1, self.groups)
        x_hat = self.decoder(self._lookup(idx))
        return self.from_units(x_hat.reshape(b, -1, self.groups, self.in_dim))
