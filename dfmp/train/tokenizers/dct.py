"""DCT-bin: V uniform bins per DCT coefficient of the chunk, low frequencies first (K = T_p * D_a).

Each action dimension's chunk a[:, d] (T_p,) goes through the orthonormal DCT-II along time,

    c[f, d] = sum_t a[t, d] w_f cos(pi (t + 1/2) f / T_p),   w_0 = sqrt(1 / T_p), w_f = sqrt(2 / T_p),

and every coefficient (f, d) gets V uniform bins over its fitted [min, max] (as :mod:`bin` does for a
scalar; FAST's DCT without its rounding and variable-length BPE, so K is fixed). A token decodes to its
bin's centre and the inverse DCT (the transpose: the basis is orthonormal) gives the actions, so the
squared round-trip error in time equals the sum over coefficients of each one's quantization error.
``width="shared"`` gives every coefficient of a dimension the DC coefficient's bin width instead (FAST's single
quantization step): the high frequencies, which in demonstrations are small and noise-like, then fall in a few
bins, so their tokens are nearly deterministic and do not dominate the loss (with per-coefficient ranges their
tokens spread over ~3.6 nats each on pick_place, 12 of 16 frequencies of noise to learn); it needs a larger V
for the same round-trip error (V = 256 shared is about V = 64 per-step bins).

Why this tokenizer: DFMP draws every token of a chunk from its own categorical, so with per-step bins a
sample at temperature 1 carries independent per-step noise (a jerky chunk). Here a token's noise moves one
cosine over the whole chunk, and the bins of the high frequencies, whose fitted range is small, are fine:
token noise becomes smooth in time. Tokens are frequency-major, k = f * D_a + d; they describe the whole
chunk (``token_steps`` = -1, so a prefix of executed steps cannot be clamped token by token: DFMP steers its
draws towards the prefix instead, :meth:`DCTTokenizer.prefix_guidance`), and they are grouped D_a per frequency
(``token_positions``), so DFMP's ``step`` layout runs its U-Net over the T_p frequencies.
"""

from __future__ import annotations

import math

import torch

from dfmp.train.errors import TokenizerError
from dfmp.train.tokenizers.base import Tokenizer, register_tokenizer

WIDTHS = ("coefficient", "shared")
"""``coefficient``: each coefficient's bins span its own fitted [min, max]; ``shared``: every coefficient of a
dimension gets the bin width of its DC coefficient (FAST's one quantization step), centred on its fitted mean."""

_MIN_WIDTH = 1e-6
"""A constant coefficient gets this range so that its bins stay well defined."""


def dct_matrix(horizon: int) -> torch.Tensor:
    """(T_p, T_p) orthonormal DCT-II matrix M: c = M a for a chunk a (T_p,), a = M^T c."""
    t = torch.arange(horizon, dtype=torch.float64)
    f = t[:, None]
    m = torch.cos(math.pi * (t[None, :] + 0.5) * f / horizon) * math.sqrt(2.0 / horizon)
    m[0] /= math.sqrt(2.0)
    return m.float()


@register_tokenizer("dct")
class DCTTokenizer(Tokenizer):
    """Uniform bins over each fitted DCT coefficient (frequency f, dimension d) of the chunk."""

    ordinal = True
    guides_prefix = True

    def __init__(self, vocab_size: int, action_dim: int, horizon: int, seed: int = 0, width: str = "coefficient") -> None:
        super().__init__(vocab_size, action_dim, horizon, seed)
        if width not in WIDTHS:
            raise TokenizerError(f"dct width must be one of {WIDTHS}, got {width!r}")
        self.width = width
        self.register_buffer("basis", dct_matrix(horizon))
        self.register_buffer("low", -torch.ones(horizon, action_dim))
        self.register_buffer("high", torch.ones(horizon, action_dim))

    def tokens_per_chunk(self, horizon: int) -> int:
        return horizon * self.action_dim

    def token_steps(self) -> torch.Tensor:
        return torch.full((self.num_tokens,), -1, dtype=torch.long)

    def token_positions(self) -> torch.Tensor:
        return torch.arange(self.num_tokens) // self.action_dim

    def time_basis(self) -> torch.Tensor:
        return self.basis

    def coefficients(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, T_p, D_a) actions -> (B, T_p, D_a) DCT coefficients (row f = frequency f)."""
        return torch.einsum("ft,btd->bfd", self.basis, actions)

    @property
    def bin_width(self) -> torch.Tensor:
        """(T_p, D_a) width of one bin of each coefficient, normalized action units."""
        return (self.high - self.low) / self.vocab_size

    def _extra_config(self) -> dict:
        return {"width": self.width}

    def _fit(self, actions: torch.Tensor) -> None:
        c = self.coefficients(actions)
        low, high = c.amin(dim=0), c.amax(dim=0)
        high = torch.maximum(high, low + _MIN_WIDTH)
        if self.width == "shared":  # the DC's range for every frequency, centred on each coefficient's mean
            span = (high[0] - low[0]).expand_as(high)
            mid = c.mean(dim=0)
            mid[0] = (high[0] + low[0]) / 2
            low, high = mid - span / 2, mid + span / 2
        self.low.copy_(low)
        self.high.copy_(high)

    def _encode(self, actions: torch.Tensor) -> torch.Tensor:
        u = (self.coefficients(actions) - self.low) / self.bin_width
        return torch.floor(u).long().clamp_(0, self.vocab_size - 1).reshape(actions.shape[0], -1)

    def _decode(self, tokens: torch.Tensor) -> torch.Tensor:
        idx = tokens.reshape(tokens.shape[0], self.horizon, self.action_dim).float()
        return self._decode_values((self.low + (idx + 0.5) * self.bin_width).reshape(tokens.shape[0], -1))

    def centres(self) -> torch.Tensor:
        """(T_p, D_a, V) the coefficient value each token decodes to."""
        j = torch.arange(self.vocab_size, device=self.low.device, dtype=self.low.dtype)
        return self.low[..., None] + (j + 0.5) * self.bin_width[..., None]

    def _token_values(self) -> torch.Tensor:
        return self.centres().reshape(self.num_tokens, self.vocab_size)  # frequency-major, as the tokens

    def _decode_values(self, values: torch.Tensor) -> torch.Tensor:
        c = values.reshape(values.shape[0], self.horizon, self.action_dim).float()
        return torch.einsum("ft,bfd->btd", self.basis, c)

    def prefix_guidance(self, x: torch.Tensor, logits: torch.Tensor, actions: torch.Tensor, known: torch.Tensor,
                        sigma: float) -> torch.Tensor:
        """Inpainting a plan's executed steps into a draw of DCT tokens (soft, as a likelihood).

        Every coefficient is taken at its current value (a drawn token) or, still masked (x = V), at its
        posterior mean under ``logits``: mu (B, T_p, D_a). The known rows' residual r = a - M^T mu (zero on the
        other rows) changes by -m_f delta when coefficient (f, d) alone moves by delta = c_v - mu_fd to token v
        (m_f: basis vector f on the known rows), so the Gaussian log-likelihood of the match changes by

            g(f, d, v) = (2 delta <m_f, r_d> - delta^2 |m_f|^2) / (2 sigma^2),

        which is added to token (f, d)'s logit for value v. Args: x (B, K) in [0, V]; logits (B, K, V);
        actions (B, T_p, D_a) normalized; known (B, T_p) bool; sigma [normalized action units]. Returns (B, K, V).
        """
        b, v = x.shape[0], self.vocab_size
        shape = (b, self.horizon, self.action_dim)
        centres = self.centres()  # (F, D, V)
        xs = x.reshape(shape)
        masked = xs >= v
        mean = (logits.float().reshape(*shape, v).softmax(-1) * centres).sum(-1)
        current = centres.expand(b, -1, -1, -1).gather(-1, xs.clamp(max=v - 1).unsqueeze(-1)).squeeze(-1)
        mu = torch.where(masked, mean, current)
        w = known.to(mu.dtype)  # (B, T_p)
        r = (actions.to(mu.dtype) - torch.einsum("ft,bfd->btd", self.basis, mu)) * w[..., None]
        mr = torch.einsum("ft,btd->bfd", self.basis, r)  # <m_f, r_d> over the known rows
        mm = torch.einsum("ft,bt->bf", self.basis**2, w)  # |m_f|^2 over the known rows
        delta = centres - mu[..., None]  # (B, F, D, V)
        g = (2 * delta * mr[..., None] - delta**2 * mm[:, :, None, None]) / (2 * sigma**2)
        return g.reshape(b, -1, v)

    def _bin_coordinate(self, actions: torch.Tensor) -> torch.Tensor:
        """Coefficient (f, d)'s bin coordinate u = (c - low) / width - 1/2, laid out (B, T_p, D_a) like the tokens."""
        return (self.coefficients(actions) - self.low) / self.bin_width - 0.5
