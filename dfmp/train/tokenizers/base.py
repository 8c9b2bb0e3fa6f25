"""The action-tokenizer contract and its registry.

A tokenizer maps a chunk of normalized continuous actions to a short sequence of discrete tokens
and back:

    fit(actions (N, T_p, D_a))                  data-dependent state (bin edges, tree, codebook)
    encode(actions (B, T_p, D_a)) -> (B, K)     int64 tokens in [0, V)
    decode(tokens (B, K)) -> (B, T_p, D_a)      float32 actions

Actions are normalized to [-1, 1] per dimension before they reach a tokenizer. K is
``tokens_per_chunk(T_p)`` and depends on the tokenizer (T_p * D_a for per-dimension schemes,
T_p for joint-space schemes, 1 for one token per chunk). A tokenizer is an ``nn.Module`` whose
state lives in buffers of fixed shape, so a policy's safetensors file carries it and a freshly
constructed tokenizer with the same ``config()`` loads it with ``load_state_dict``.

Each tokenizer registers itself once with ``@register_tokenizer("name")`` (a
:class:`dfmp.registry.Registry`); ``make_tokenizer`` reads the registry, which is filled lazily
from the modules of this package.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from dfmp.registry import Registry
from dfmp.train.errors import TokenizerError

TOKENIZERS: Registry[type[Tokenizer]] = Registry(
    "tokenizer", error=TokenizerError, package="dfmp.train.tokenizers", skip=("base", "vq", "compare")
)
"""Registered tokenizer classes by name (filled lazily from this package's modules)."""

register_tokenizer = TOKENIZERS.register
"""Class decorator: ``@register_tokenizer("bin")`` registers a :class:`Tokenizer` subclass (and sets its ``name``)."""


def available_tokenizers() -> list[str]:
    """Names of every registered tokenizer, sorted."""
    return list(TOKENIZERS.names())


def make_tokenizer(name: str, vocab_size: int, action_dim: int, horizon: int, **kw: Any) -> Tokenizer:
    """Build an (unfitted) tokenizer by registry name.

    Args:
        name: registry name, e.g. ``"bin"``; see :func:`available_tokenizers`.
        vocab_size: V, the number of distinct token values.
        action_dim: D_a.
        horizon: T_p, actions per chunk.
        **kw: tokenizer-specific options (e.g. ``steps`` for the VQ tokenizers).
    """
    return TOKENIZERS.get(name)(vocab_size=vocab_size, action_dim=action_dim, horizon=horizon, **kw)


def tokenizer_from_config(config: dict[str, Any]) -> Tokenizer:
    """Rebuild an unfitted tokenizer from :meth:`Tokenizer.config`; load its state_dict next."""
    cfg = dict(config)
    name = cfg.pop("name", None)
    if name is None:
        raise TokenizerError(f"tokenizer config has no 'name': {config}")
    return make_tokenizer(name, **cfg)


def _positive_int(value: Any, what: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise TokenizerError(f"{what} must be an integer >= {minimum}, got {value!r}")
    return int(value)


class Tokenizer(nn.Module, ABC):
    """Base of every action tokenizer (see the module docstring for the contract).

    Subclasses implement ``tokens_per_chunk``, ``_fit``, ``_encode`` and ``_decode``; the base
    validates shapes, dtypes, finiteness and token ranges, and tracks whether ``fit`` ran.
    """

    name: ClassVar[str] = ""

    def __init__(self, vocab_size: int, action_dim: int, horizon: int, seed: int = 0) -> None:
        super().__init__()
        self.vocab_size = _positive_int(vocab_size, "vocab_size", minimum=2)
        self.action_dim = _positive_int(action_dim, "action_dim")
        self.horizon = _positive_int(horizon, "horizon (T_p)")
        self.seed = _positive_int(seed, "seed", minimum=0)
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    # --- what subclasses implement -------------------------------------------------------------
    @abstractmethod
    def tokens_per_chunk(self, horizon: int) -> int:
        """K, the number of tokens for a chunk of ``horizon`` actions."""

    @abstractmethod
    def token_steps(self) -> torch.Tensor:
        """(K,) int64: the time step in [0, T_p) each token describes, or -1 for a token that
        describes the whole chunk (used to clamp tokens of already-known steps when inpainting)."""

    def token_positions(self) -> torch.Tensor:
        """(K,) int64: the position on the policy network's sequence axis each token belongs to (tokens that
        share a position are read together, e.g. the D_a tokens of one step). Default: :meth:`token_steps`;
        a tokenizer whose tokens describe the whole chunk may still group them (DCT: by frequency)."""
        return self.token_steps()

    @abstractmethod
    def _fit(self, actions: torch.Tensor) -> None:
        """Fit state to validated float32 actions (N, T_p, D_a) on this module's device."""

    @abstractmethod
    def _encode(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, T_p, D_a) float32 -> (B, K) int64 in [0, V)."""

    @abstractmethod
    def _decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, K) int64 in [0, V) -> (B, T_p, D_a) float32."""

    def _extra_config(self) -> dict[str, Any]:
        """Subclass options that ``config()`` must carry to rebuild this tokenizer."""
        return {}

    ordinal: ClassVar[bool] = False
    """Whether token j of a scalar lies next to tokens j ± 1 in action space (then :meth:`soft_targets`)."""

    def _bin_coordinate(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, T_p, D_a) -> (B, T_p, D_a) continuous bin position u in [0, V - 1] (bin j's centre at u = j).
        Ordinal tokenizers override it; every other tokenizer refuses soft targets here."""
        raise TokenizerError(f"tokenizer {self.name!r} has no ordinal bins; soft targets need a per-scalar bin "
                             f"tokenizer (ordinal = True: bin, quantile)")

    def _token_values(self) -> torch.Tensor:
        """(K, V) the value token k stands for at index j, in a space where :meth:`_decode_values` is affine
        (bin, quantile: the action scalar; dct: the coefficient). Ordinal tokenizers override it."""
        raise TokenizerError(f"tokenizer {self.name!r} has no ordinal bins; a local-mean decode needs a per-scalar "
                             f"bin tokenizer (ordinal = True: bin, quantile, dct)")

    def _decode_values(self, values: torch.Tensor) -> torch.Tensor:
        """(B, K) token values (:meth:`_token_values`'s space, fractional allowed) -> (B, T_p, D_a) actions."""
        raise TokenizerError(f"tokenizer {self.name!r} has no ordinal bins")

    def decode_local(self, tokens: torch.Tensor, logits: torch.Tensor, window: int) -> torch.Tensor:
        """Decode each token to the posterior mean of its value over the bins within ``window`` of the drawn one.

        For drawn tokens x (B, K) and the posterior logits (B, K, V) each was drawn from, token k decodes to

            v̄_k = Σ_{|j - x_k| <= w} p_kj v_kj / Σ_{|j - x_k| <= w} p_kj,   p_k = softmax(logits_k),

        with v_kj the value of bin j (:meth:`_token_values`): the draw picks the mode (which of two far-apart bin
        groups), the mean within ±w bins removes the bin-to-bin noise of a draw inside that mode. w = 0 is
        :meth:`decode`. A row of logits that is not finite (a token that was never drawn, e.g. a clamped
        prefix token: pass NaN there) decodes to its bin's own value. Only ordinal tokenizers (bin, quantile,
        dct). Returns (B, T_p, D_a) normalized actions.
        """
        if not self.ordinal:
            self._token_values()  # raises the ordinal error
        if window < 0:
            raise TokenizerError(f"{self.name}: decode_local window must be >= 0 bins, got {window}")
        if window == 0:
            return self.decode(tokens)
        tokens, logits = self._check_drawn(tokens, logits, "decode_local")
        j = torch.arange(self.vocab_size, device=tokens.device)
        return self._decode_within(tokens, logits, (j - tokens[..., None]).abs() <= window)

    def decode_mode(self, tokens: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        """Decode each token to the posterior mean of its value over the drawn token's whole mode.

        As :meth:`decode_local`, with the window replaced by the mode the draw x_k fell in (:func:`mode_bins`):
        a unimodal posterior decodes to its mean whatever bin was drawn (no draw noise is left), a posterior with
        two separated modes (a gripper open or closed, a pillar passed left or right) decodes to the mean of the
        drawn one and never to a value between them. (B, K) tokens, (B, K, V) logits -> (B, T_p, D_a).
        """
        if not self.ordinal:
            self._token_values()  # raises the ordinal error
        tokens, logits = self._check_drawn(tokens, logits, "decode_mode")
        known = torch.isfinite(logits).all(-1, keepdim=True)
        p = torch.where(known, logits, 0.0).softmax(-1)
        return self._decode_within(tokens, logits, mode_bins(p, tokens))

    def _check_drawn(self, tokens: torch.Tensor, logits: torch.Tensor, what: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Validated (B, K) int64 tokens and (B, K, V) float32 logits on this module's device."""
        tokens = self._check_tokens(tokens)
        if tuple(logits.shape) != (*tokens.shape, self.vocab_size):
            raise TokenizerError(f"{self.name}: {what} expects logits of shape (B, K, V) = "
                                 f"{(*tokens.shape, self.vocab_size)}, got {tuple(logits.shape)}")
        return tokens.to(self.fitted.device, torch.long), logits.to(self.fitted.device, torch.float32)

    @torch.no_grad()
    def _decode_within(self, x: torch.Tensor, logits: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        """Posterior mean of each token's value over the bins ``keep`` (B, K, V) bool (which holds the drawn bin);
        a row of logits that is not finite decodes to its drawn bin's own value."""
        known = torch.isfinite(logits).all(-1, keepdim=True)  # (B, K, 1)
        own = torch.arange(self.vocab_size, device=x.device) == x[..., None]
        weight = torch.where(known, logits.masked_fill(~keep, -math.inf).softmax(-1), own.float())
        return self._decode_values((weight * self._token_values()).sum(-1))

    def soft_targets(self, actions: torch.Tensor, sigma_bins: float) -> torch.Tensor:
        """Ordinal label smoothing: (B, T_p, D_a) actions -> (B, K, V) target distributions,
        q_j ∝ exp(-(j - u)² / 2σ²) around each scalar's continuous bin coordinate u
        (:meth:`_bin_coordinate`), σ = ``sigma_bins`` bins. Only ordinal tokenizers have it."""
        actions = self._check_actions(actions, "soft_targets")
        u = self._bin_coordinate(actions).clamp(0, self.vocab_size - 1)
        j = torch.arange(self.vocab_size, device=actions.device, dtype=actions.dtype)
        logq = -0.5 * ((j - u.reshape(actions.shape[0], -1, 1)) / sigma_bins) ** 2
        return logq.softmax(dim=-1)

    # --- the public contract -------------------------------------------------------------------
    @property
    def num_tokens(self) -> int:
        """K for this tokenizer's own horizon T_p."""
        return self.tokens_per_chunk(self.horizon)

    @property
    def is_fitted(self) -> bool:
        """Whether ``fit`` ran (or a fitted state was loaded)."""
        return bool(self.fitted.item())

    def config(self) -> dict[str, Any]:
        """JSON-able constructor arguments; ``tokenizer_from_config(config())`` rebuilds it unfitted."""
        return {
            "name": self.name,
            "vocab_size": self.vocab_size,
            "action_dim": self.action_dim,
            "horizon": self.horizon,
            "seed": self.seed,
            **self._extra_config(),
        }

    def fit(self, actions: np.ndarray | torch.Tensor) -> Tokenizer:
        """Fit to normalized action chunks (N, T_p, D_a); returns ``self``.

        Raises:
            TokenizerError: NaN/Inf, wrong shape, or a vocabulary the data cannot support.
        """
        data = torch.as_tensor(np.asarray(actions, dtype=np.float32) if not torch.is_tensor(actions) else actions)
        data = self._check_actions(data.to(self.fitted.device, torch.float32), "fit")
        if data.shape[0] == 0:
            raise TokenizerError(f"{self.name}: fit needs at least one action chunk, got shape {tuple(data.shape)}")
        self._fit(data)
        self.fitted.fill_(True)
        return self

    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        """Tokenize normalized actions (B, T_p, D_a) -> int64 tokens (B, K) in [0, V)."""
        self._check_fitted()
        actions = self._check_actions(torch.as_tensor(actions), "encode")
        with torch.no_grad():
            return self._encode(actions.to(self.fitted.device, torch.float32))

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Map int64 tokens (B, K) in [0, V) back to normalized actions (B, T_p, D_a), float32."""
        tokens = self._check_tokens(tokens)
        with torch.no_grad():
            return self._decode(tokens.to(self.fitted.device, torch.long))

    def _check_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        """``tokens`` as a tensor after the checks of :meth:`decode`: fitted, shape (B, K), integers in [0, V)."""
        self._check_fitted()
        tokens = torch.as_tensor(tokens)
        if tokens.dim() != 2 or tokens.shape[1] != self.num_tokens:
            raise TokenizerError(
                f"{self.name}: decode expects tokens of shape (B, {self.num_tokens}), got {tuple(tokens.shape)}"
            )
        if tokens.dtype.is_floating_point or tokens.dtype == torch.bool:
            raise TokenizerError(f"{self.name}: tokens must be an integer tensor, got {tokens.dtype}")
        if tokens.numel() and (int(tokens.min()) < 0 or int(tokens.max()) >= self.vocab_size):
            raise TokenizerError(
                f"{self.name}: tokens must lie in [0, {self.vocab_size}), got range "
                f"[{int(tokens.min())}, {int(tokens.max())}]"
            )
        return tokens

    def _apply(self, fn, recurse: bool = True):
        """Keep the tokenizer's state in float32: a dtype cast of the enclosing policy (e.g.
        ``policy.to(torch.bfloat16)`` for bf16 inference) only moves the tokenizer to the new
        device, so bin edges, leaves and VQ weights keep their precision."""
        probe = fn(torch.zeros((), device=self.fitted.device))
        if isinstance(probe, torch.Tensor) and probe.is_floating_point() and probe.dtype != torch.float32:
            device = probe.device
            return super()._apply(lambda t: t.to(device), recurse)
        return super()._apply(fn, recurse)

    # --- helpers for subclasses ----------------------------------------------------------------
    def _require_samples(self, count: int, what: str) -> None:
        """Refuse a vocabulary larger than the number of ``what`` the data provides."""
        if count < self.vocab_size:
            raise TokenizerError(
                f"{self.name}: vocab_size={self.vocab_size} needs at least {self.vocab_size} {what}, "
                f"the data has {count}; use a smaller vocabulary or more data"
            )

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise TokenizerError(f"{self.name}: call fit(actions) (or load a fitted state) before encode/decode")

    def _check_actions(self, actions: torch.Tensor, where: str) -> torch.Tensor:
        expected = (self.horizon, self.action_dim)
        if actions.dim() != 3 or tuple(actions.shape[1:]) != expected:
            raise TokenizerError(
                f"{self.name}: {where} expects actions of shape (B, {expected[0]}, {expected[1]}) "
                f"= (B, T_p, D_a), got {tuple(actions.shape)}"
            )
        if not actions.dtype.is_floating_point:
            raise TokenizerError(f"{self.name}: {where} expects float actions, got {actions.dtype}")
        if not bool(torch.isfinite(actions).all()):
            bad = int((~torch.isfinite(actions)).sum())
            raise TokenizerError(f"{self.name}: {where} got {bad} NaN/Inf values in the actions")
        return actions

    def time_basis(self) -> torch.Tensor | None:
        """(P, T_p) linear map from the token positions (:meth:`token_positions`) to time steps when the
        positions are a transform of time (dct: its DCT-II matrix, rows = frequencies), else None. DFMP's
        ``spectral`` layout runs its U-Net in time through it."""
        return None

    guides_prefix: ClassVar[bool] = False
    """Whether :meth:`prefix_guidance` exists: a tokenizer whose tokens describe the whole chunk, so that a plan's
    executed steps cannot be clamped token by token, can still steer a sampler towards them (dct)."""

    def prefix_guidance(self, x: torch.Tensor, logits: torch.Tensor, actions: torch.Tensor, known: torch.Tensor,
                        sigma: float) -> torch.Tensor:
        """Logit offsets (B, K, V) that steer a draw towards chunks whose ``known`` rows (B, T_p) bool match
        ``actions`` (B, T_p, D_a): the log of a Gaussian likelihood of std ``sigma`` of the match. Only where
        :attr:`guides_prefix`."""
        raise TokenizerError(f"tokenizer {self.name!r} cannot guide a sampler towards a prefix")

    def extra_repr(self) -> str:
        return f"V={self.vocab_size}, D_a={self.action_dim}, T_p={self.horizon}, K={self.num_tokens}"


MODE_PEAK_FLOOR = 0.05
"""A local maximum of a posterior row is a mode's peak when its probability is at least this fraction of the row's
highest (:func:`mode_bins`): the wiggles of a row's far tail are not modes."""
MODE_DIP = 0.5
"""Two neighbouring peaks are separate modes when the lowest bin between them has at most this fraction of the lower
peak's probability (:func:`mode_bins`); a shallower dip is one mode with a notch."""


def mode_bins(p: torch.Tensor, x: torch.Tensor, floor: float = MODE_PEAK_FLOOR, dip: float = MODE_DIP) -> torch.Tensor:
    """The bins of the mode that bin x fell in: (..., V) probabilities, (...) int64 bins -> (..., V) bool.

    Peaks are the local maxima with p >= ``floor`` · max p. Between two neighbouring peaks a and b the row splits at
    the lowest bin m (the first if tied) when p_m <= ``dip`` · min(p_a, p_b); the split bin goes to the right-hand
    mode. A mode runs from one split to the next (the first and last run to the row's ends), so every bin lies in
    exactly one mode and a row with one peak is one mode.
    """
    v = p.shape[-1]
    j = torch.arange(v, device=p.device).expand_as(p)
    lower = torch.cat([torch.full_like(p[..., :1], -1.0), p[..., :-1]], -1)
    upper = torch.cat([p[..., 1:], torch.full_like(p[..., :1], -1.0)], -1)
    peak = (p > lower) & (p >= upper) & (p >= floor * p.amax(-1, keepdim=True))
    prev = torch.where(peak, j, -1).cummax(-1).values  # the nearest peak at or left of each bin (-1: none)
    nxt = torch.where(peak, j, v).flip(-1).cummin(-1).values.flip(-1)  # ... at or right of it (v: none)
    gap = (prev >= 0) & (nxt < v) & ~peak  # strictly between two peaks; the gap is named by its left peak
    gid = prev.clamp(min=0)
    low = torch.full_like(p, math.inf).scatter_reduce(-1, gid, torch.where(gap, p, math.inf), "amin")
    first = torch.full_like(j, v).scatter_reduce(-1, gid, torch.where(gap & (p == low.gather(-1, gid)), j, v), "amin")
    split = gap & (j == first.gather(-1, gid))
    sides = torch.minimum(p.gather(-1, gid), p.gather(-1, nxt.clamp(max=v - 1)))
    split &= p <= dip * sides
    mode = split.long().cumsum(-1)
    return mode == mode.gather(-1, x[..., None].long())
