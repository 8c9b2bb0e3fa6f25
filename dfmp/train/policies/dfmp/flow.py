"""Discrete flow matching on a factorized mixture path: pure functions, no modules.

Tokens x (B, K) take values in [0, V) (plus a mask token V with the mask source). Each token
follows the mixture path with scheduler kappa(t) = t^2, independently given its endpoints:

    p_t(x | x0, x1) = (1 - kappa(t)) delta(x, x0) + kappa(t) delta(x, x1),

i.e. x_t = x1 with probability t^2, else x0. The conditional velocity (a CTMC rate matrix
column; it sums to zero over y) is

    u_t(y, x | x0, x1) = kappa'(t) / (1 - kappa(t)) [delta(y, x1) - delta(y, x)]
                       = 2t / (1 - t^2)           [delta(y, x1) - delta(y, x)],

and the marginal velocity replaces delta(y, x1) by the posterior p_{1|t}(y | x_t) the network
predicts. Training minimises the generalized-KL (Bregman) loss of Gat et al. (2024) / Lipman et
al. ("Flow Matching Guide and Code", 2024) for this path, whose minimiser is the true posterior;
plain cross-entropy on x1 is the option. t is drawn in [0, 1 - eps) because the jump weight
2t / (1 - t^2) diverges at t = 1. Sampling runs Euler steps of the CTMC from t = 0; the last
step draws x1 from the posterior.

Written from the papers; the public reference library (facebookresearch/flow_matching) is
CC-BY-NC and is not used.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from dfmp.train.errors import TrainError

LOSSES = ("kl", "ce")
"""``kl``: generalized-KL / Bregman loss of the mixture path; ``ce``: cross-entropy on x1."""

SOURCES = ("uniform", "mask")
"""``uniform``: x0 uniform over [0, V); ``mask``: x0 is the extra mask token V everywhere."""

JUMPS = ("euler", "exact")
"""Per-step jump probability of the sampler, see :func:`jump_probability`."""

UNMASKS = ("random", "confidence", "peak")
"""Which tokens leave the mask in a step: ``random`` (the CTMC's Euler jumps), ``confidence`` (the ones whose
draw the posterior is surest of, :func:`sample_tokens_confident`; mask source only) or ``peak`` (the positions whose
posterior is sharpest, whatever was drawn there: the same order without its bias towards a majority mode where the
posterior is consistent, though not on the trained avoid network, BENCHMARKS 8e; mask source only)."""

ORDERS = ("draw", "peak")
"""What orders confidence unmasking (:func:`sample_tokens_confident`): the drawn value's probability (MaskGIT) or
the position's most probable value's (independent of the draw)."""

ORDER_OF_UNMASK: dict[str, str] = {"confidence": "draw", "peak": "peak"}
"""The :data:`UNMASKS` that run :func:`sample_tokens_confident` (mask source only), and the order each asks it for."""


def kappa(t: Tensor) -> Tensor:
    """Scheduler kappa(t) = t^2: probability that a token has reached x1 by time t."""
    return t * t


def dkappa(t: Tensor) -> Tensor:
    """kappa'(t) = 2t."""
    return 2 * t


def jump_rate(t: Tensor) -> Tensor:
    """kappa'(t) / (1 - kappa(t)) = 2t / (1 - t^2), the rate of jumping to x1 at time t in [0, 1)."""
    return dkappa(t) / (1 - kappa(t))


def sample_time(batch: int, eps: float = 1e-3, generator: torch.Generator | None = None, device=None) -> Tensor:
    """t ~ U[0, 1 - eps), shape (B,), float32."""
    if not 0 < eps < 1:
        raise TrainError(f"eps must lie in (0, 1), got {eps}")
    gen_device = generator.device if generator is not None else device
    t = torch.rand(batch, generator=generator, device=gen_device) * (1 - eps)
    return t.to(device) if device is not None else t


def sample_source(
    shape: tuple[int, ...], vocab_size: int, source: str = "uniform", generator: torch.Generator | None = None, device=None
) -> Tensor:
    """Source tokens x0 of ``shape`` (B, K), int64: uniform in [0, V), or all mask token V."""
    if source == "uniform":
        gen_device = generator.device if generator is not None else device
        x0 = torch.randint(vocab_size, shape, generator=generator, device=gen_device)
        return x0.to(device) if device is not None else x0
    if source == "mask":
        return torch.full(shape, vocab_size, dtype=torch.long, device=device)
    raise TrainError(f"unknown source {source!r}; allowed: {', '.join(SOURCES)}")


def _expand_time(t: Tensor, like: Tensor) -> Tensor:
    """t (B,) -> (B, 1, ..., 1) broadcastable against ``like`` (B, K, ...)."""
    t = torch.as_tensor(t, dtype=torch.float32, device=like.device)
    if t.ndim == 0:
        t = t.expand(like.shape[0])
    return t.reshape(-1, *([1] * (like.ndim - 1)))


def sample_path(x0: Tensor, x1: Tensor, t: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Draw x_t from the mixture path: per token x1 with probability kappa(t) = t^2, else x0.

    Args:
        x0, x1: (B, K) int64 source and target tokens.
        t: (B,) times in [0, 1].
    Returns:
        x_t (B, K) int64.
    """
    if x0.shape != x1.shape:
        raise TrainError(f"x0 and x1 must have the same shape, got {tuple(x0.shape)} and {tuple(x1.shape)}")
    gen_device = generator.device if generator is not None else x1.device
    u = torch.rand(x1.shape, generator=generator, device=gen_device).to(x1.device)
    return torch.where(u < kappa(_expand_time(t, x1)), x1, x0)


def generalized_kl_loss(logits: Tensor, x1: Tensor, x_t: Tensor, t: Tensor) -> Tensor:
    """Generalized-KL (Bregman) loss of the factorized mixture path, per token, (B, K).

        l = -2t / (1 - t^2) [ p(x_t) - delta(x1, x_t) + (1 - delta(x1, x_t)) log p(x1) ]

    with p = softmax(logits) the predicted posterior over [0, V). Its expectation over
    x1 ~ q(. | x_t) is minimised exactly at p = q. A mask token x_t = V has p(x_t) = 0.

    Args:
        logits: (B, K, V); x1: (B, K) in [0, V); x_t: (B, K) in [0, V] ; t: (B,) in [0, 1).
    """
    log_p = F.log_softmax(logits.float(), dim=-1)
    vocab = logits.shape[-1]
    log_p_x1 = log_p.gather(-1, x1.unsqueeze(-1)).squeeze(-1)
    in_vocab = x_t < vocab
    p_xt = log_p.gather(-1, x_t.clamp(max=vocab - 1).unsqueeze(-1)).squeeze(-1).exp() * in_vocab
    same = (x1 == x_t).float()
    rate = jump_rate(_expand_time(t, x1))
    return -rate * (p_xt - same + (1 - same) * log_p_x1)


def cross_entropy_loss(logits: Tensor, x1: Tensor) -> Tensor:
    """Cross-entropy -log p(x1) per token, (B, K), for logits (B, K, V) and x1 (B, K)."""
    log_p = F.log_softmax(logits.float(), dim=-1)
    return -log_p.gather(-1, x1.unsqueeze(-1)).squeeze(-1)


def soft_cross_entropy_loss(logits: Tensor, target: Tensor) -> Tensor:
    """Cross-entropy -Σ_j q_j log p_j per token, (B, K), for logits (B, K, V) and target distributions q (B, K, V)."""
    return -(target * F.log_softmax(logits.float(), dim=-1)).sum(-1)


def token_loss(logits: Tensor, x1: Tensor, x_t: Tensor, t: Tensor, kind: str = "kl") -> Tensor:
    """Per-token loss (B, K) of kind ``kl`` (generalized KL) or ``ce`` (cross-entropy)."""
    if kind == "kl":
        return generalized_kl_loss(logits, x1, x_t, t)
    if kind == "ce":
        return cross_entropy_loss(logits, x1)
    raise TrainError(f"unknown loss {kind!r}; allowed: {', '.join(LOSSES)}")


def flow_loss(logits: Tensor, x1: Tensor, x_t: Tensor, t: Tensor, kind: str = "kl") -> Tensor:
    """Mean token loss (scalar) of kind ``kl`` (generalized KL) or ``ce`` (cross-entropy)."""
    return token_loss(logits, x1, x_t, t, kind).mean()


def _draw(logits: Tensor, temperature: float, generator: torch.Generator | None, min_p: float = 0.0) -> Tensor:
    """One draw per row of softmax(logits / temperature) (..., V) -> (...) int64; temperature 0 = argmax.

    Gumbel-max: argmax(logits / T + G) with G = -log(-log U), U ~ U(0, 1), is an exact draw from the
    softmax and costs a third of softmax + multinomial here (0.19 vs 0.64 ms for 112 x 256 logits).

    ``min_p`` > 0 (min-p sampling): values whose probability is below ``min_p`` times the row's most probable
    one are left out and the rest renormalized, p(v) / p_max >= min_p <=> l_v / T - l_max / T >= log(min_p):
    the tail goes, while two modes of comparable weight both stay (unlike a lower temperature, their ratio is kept).
    """
    if temperature == 0:
        return logits.argmax(dim=-1)
    scaled = logits.float() / temperature
    if min_p > 0:
        top = scaled.amax(dim=-1, keepdim=True)
        scaled = scaled.masked_fill(scaled < top + math.log(min_p), -math.inf)
    return (scaled + _gumbel(logits.shape, generator, logits.device)).argmax(dim=-1)


def _gumbel(shape: tuple[int, ...], generator: torch.Generator | None, device) -> Tensor:
    """Standard Gumbel noise of ``shape``: -log(-log U), U ~ U(0, 1)."""
    gen_device = generator.device if generator is not None else device
    u = torch.rand(shape, generator=generator, device=gen_device).to(device)
    return -torch.log(-torch.log(u.clamp_(min=1e-20, max=1.0 - 1e-7)))


def _jumps(x: Tensor, p_jump: float, generator: torch.Generator | None) -> Tensor:
    """Which tokens of x (B, K) jump in a step: bool (B, K), each True with probability ``p_jump``."""
    gen_device = generator.device if generator is not None else x.device
    return torch.rand(x.shape, generator=generator, device=gen_device).to(x.device) < p_jump


def clamp_prefix(x: Tensor, prefix: tuple[Tensor, Tensor] | None) -> Tensor:
    """Overwrite known tokens: x (B, K) where mask (B, K) bool is set takes prefix tokens (B, K)."""
    if prefix is None:
        return x
    tokens, mask = prefix
    if tokens.shape != x.shape or mask.shape != x.shape:
        raise TrainError(
            f"prefix tokens and mask must both be {tuple(x.shape)} = (B, K), "
            f"got {tuple(tokens.shape)} and {tuple(mask.shape)}"
        )
    return torch.where(mask.to(torch.bool), tokens.to(x.dtype), x)


def jump_probability(t: float, h: float, jump: str = "euler") -> float:
    """Probability that a token jumps to its posterior draw in the step from t to t + h.

    ``euler``: min(1, h kappa'(t) / (1 - kappa(t))), the Euler step of the CTMC.
    ``exact``: (kappa(t + h) - kappa(t)) / (1 - kappa(t)), the probability that the conditional
    path reaches x1 in (t, t + h] given it had not by t; with the true posterior, a token's
    marginal then stays on the path at every grid time (Euler lags it by O(h)).
    """
    if jump == "euler":
        return min(1.0, h * float(jump_rate(torch.tensor(t))))
    if jump == "exact":
        k0, k1 = float(kappa(torch.tensor(t))), float(kappa(torch.tensor(min(t + h, 1.0))))
        return min(1.0, (k1 - k0) / (1.0 - k0))
    raise TrainError(f"unknown jump {jump!r}; allowed: {', '.join(JUMPS)}")


def euler_step(
    x_t: Tensor,
    posterior_logits: Tensor | Callable[[], Tensor],
    t: float,
    h: float,
    generator: torch.Generator | None = None,
    last: bool = False,
    jump: str = "euler",
    temperature: float = 1.0,
    last_argmax: bool = False,
    free: Tensor | None = None,
    record: Tensor | None = None,
    min_p: float = 0.0,
) -> Tensor:
    """One Euler step of the CTMC from t to t + h for tokens x_t (B, K), driven by posterior logits (B, K, V).

    Euler: P(x_{t+h} = y) = delta(y, x_t) + h u_t(y, x_t) with u_t = 2t/(1 - t^2) [p(y) - delta(y, x_t)],
    i.e. each token jumps with probability min(1, h 2t / (1 - t^2)) to a draw x1 ~ p (``jump="exact"``
    uses the integrated probability instead, see :func:`jump_probability`). Which tokens jump is drawn
    first, then x1 for those tokens only (the Gumbel noise of a draw costs more than a small network's
    call: 18 ms for 16 x 112 x 64 logits on the shared CPU, against 0.3 ms for the ~13 % that jump at
    t = 0.5); a step in which no token jumps returns x_t without asking for the posterior (the result has
    the same distribution). With ``last`` the step returns the posterior draw itself for every free token
    (the last step samples the posterior).

    Args:
        posterior_logits: the logits (B, K, V), or a zero-argument callable computing them (called at
            most once, and only when needed).
        temperature: divides the logits before the draw (1 = the learned posterior, 0 = its mode).
        last_argmax: on the last step take the posterior's mode instead of a draw.
        free: (B, K) bool, the tokens allowed to jump (None: all); the others keep their value.
        record: optional (B, K, V) float32, filled in place: the logits each token's new value was drawn
            from (for :meth:`~dfmp.train.tokenizers.Tokenizer.decode_local`); rows of tokens that did not
            jump are left as they were.
        min_p: leave out values below this fraction of the most probable one (:func:`_draw`; 0 = off).
    """
    if temperature < 0:
        raise TrainError(f"temperature must be >= 0, got {temperature}")
    check_min_p(min_p)
    logits_of = posterior_logits if callable(posterior_logits) else (lambda: posterior_logits)
    if last:
        where = torch.ones_like(x_t, dtype=torch.bool) if free is None else free
        return _draw_where(logits_of(), where, x_t, 0.0 if last_argmax else temperature, generator, record, min_p)
    p_jump = jump_probability(t, h, jump)
    if p_jump == 0.0:
        return x_t  # e.g. Euler at t = 0 (kappa'(0) = 0): nothing moves, no network call
    jumps = _jumps(x_t, p_jump, generator)
    if free is not None:
        jumps &= free
    if not bool(jumps.any()):
        return x_t  # no token jumps in this step: x stays, and the posterior is not needed
    return _draw_where(logits_of(), jumps, x_t, temperature, generator, record, min_p)


def check_min_p(min_p: float) -> None:
    """TrainError unless 0 <= ``min_p`` < 1 (1 would keep the mode only: that is temperature 0)."""
    if not 0 <= float(min_p) < 1:  # NaN fails too
        raise TrainError(f"min_p must lie in [0, 1), got {min_p!r}")


def _draw_where(logits: Tensor, where: Tensor, x_t: Tensor, temperature: float, generator: torch.Generator | None,
                record: Tensor | None = None, min_p: float = 0.0) -> Tensor:
    """x_t (B, K) with the tokens where ``where`` (B, K) bool is set replaced by draws from logits (B, K, V);
    ``record`` (B, K, V), if given, takes those tokens' logits."""
    out = x_t.clone()
    picked = logits[where]
    out[where] = _draw(picked, temperature, generator, min_p).to(out.dtype)
    if record is not None:
        record[where] = picked.float()
    return out


def sample_tokens(
    posterior_logits: Callable[[Tensor, Tensor], Tensor],
    x0: Tensor,
    steps: int = 10,
    generator: torch.Generator | None = None,
    prefix: tuple[Tensor, Tensor] | None = None,
    jump: str = "euler",
    temperature: float = 1.0,
    last_argmax: bool = False,
    record: Tensor | None = None,
    min_p: float = 0.0,
) -> Tensor:
    """Run ``steps`` :func:`euler_step` steps from x0 (B, K) at t = 0 to t = 1; returns x1 (B, K) in [0, V).

    Args:
        posterior_logits: callable (x_t (B, K), t (B,) float32) -> logits (B, K, V).
        x0: source tokens (uniform or mask).
        steps: Euler steps on the uniform grid t_i = i / steps; the last draws from the posterior.
            Which tokens jump in a step is drawn *before* the network is asked for the posterior
            (the jump does not depend on it), and a step in which no free token jumps makes no
            call: x is unchanged, so the result has the same distribution. With ``euler`` the step
            at t = 0 (rate kappa'(0) = 0) is always such a step, so ``steps`` steps cost at most
            ``steps - 1`` calls of ``posterior_logits`` (1 when steps = 1); with few tokens per chunk
            (kdtree: K = T_p = 16) the early steps are often skipped (about 2 of 9 calls).
        prefix: optional (tokens (B, K), mask (B, K) bool) of known tokens, clamped before every
            step and in the result (token-space inpainting).
        jump: ``euler`` (default) or ``exact``, see :func:`jump_probability`.
        temperature, last_argmax, record, min_p: see :func:`euler_step` (``record`` ends with the logits of every
            free token's final draw).
    """
    if steps < 1:
        raise TrainError(f"steps must be >= 1, got {steps}")
    if temperature < 0:
        raise TrainError(f"temperature must be >= 0, got {temperature}")
    jump_probability(0.0, 1.0, jump)  # validates ``jump``
    h = 1.0 / steps
    x = clamp_prefix(x0, prefix)
    free = None if prefix is None else ~prefix[1].to(torch.bool)
    for i in range(steps):
        t = i * h

        def logits(x: Tensor = x, t: float = t) -> Tensor:
            return posterior_logits(x, torch.full((x.shape[0],), t, device=x.device))

        x = euler_step(x, logits, t, h, generator, i == steps - 1, jump, temperature, last_argmax, free, record, min_p)
    return clamp_prefix(x, prefix)


UNMASK_GRIDS = ("uniform", "equal")
"""Time grids of :func:`sample_tokens_confident`: ``uniform`` t_i = i / n (kappa = t^2 unmasks few tokens first and
many last: at n = 4 and K = 112, 7, 21, 35, 49); ``equal`` t_i = sqrt(i / n), kappa(t_i) = i / n, the same number of
tokens every step (28 at n = 4), each network call still told the t whose unmasked share it sees."""


def unmask_times(steps: int, grid: str = "uniform") -> Tensor:
    """(steps + 1,) float64 times t_0 = 0 < ... < t_steps = 1 of :data:`UNMASK_GRIDS` ``grid``."""
    if grid not in UNMASK_GRIDS:
        raise TrainError(f"unmask grid must be one of {UNMASK_GRIDS}, got {grid!r}")
    u = torch.arange(0, steps + 1, dtype=torch.float64) / steps
    return u if grid == "uniform" else u.sqrt()


def unmask_schedule(free: Tensor, steps: int, grid: str = "uniform") -> Tensor:
    """(steps, B) int64: how many of each row's ``free`` (B, K) tokens are unmasked after step i,
    round(F kappa(t_{i+1})) with F free tokens per row and t_i of :func:`unmask_times` (all F after the last step)."""
    f = free.sum(-1).to(torch.float64)  # (B,)
    t = unmask_times(steps, grid)[1:]
    return torch.round(kappa(t)[:, None] * f[None, :]).long().to(free.device)


def sample_tokens_confident(
    posterior_logits: Callable[[Tensor, Tensor], Tensor],
    mask_token: int,
    shape: tuple[int, int],
    steps: int = 10,
    generator: torch.Generator | None = None,
    prefix: tuple[Tensor, Tensor] | None = None,
    temperature: float = 1.0,
    last_argmax: bool = False,
    device=None,
    choice_anneal: bool = False,
    record: Tensor | None = None,
    grid: str = "uniform",
    min_p: float = 0.0,
    order: str = "draw",
    choice_temperature: float = 1.0,
) -> Tensor:
    """Confidence-ordered unmasking from the mask source (MaskGIT's order on the mixture path's schedule).

    Start from every free token masked (x0 = ``mask_token`` = V). In step i every masked token gets a draw
    x̂ ~ softmax(logits / T); the posterior's own probability p(x̂) (at temperature 1) is its confidence, and
    draws are kept until round(F kappa(t_{i+1})) of the F free tokens are unmasked (the number the CTMC would
    have unmasked on average, see :func:`unmask_schedule`), chosen without replacement in proportion to p(x̂)
    (the top of log p(x̂) + Gumbel noise): MaskGIT's greedy order (the top of log p alone) collapsed a toy
    bimodal target to one mode, 0 / 98 of 200 chunks, where this keeps both, 44 / 55. The rest stay masked and
    are drawn again next step, now conditioned on what was kept. Unmasked tokens never change. A step that
    unmasks nothing makes no network call (with kappa = t^2 and K = 112 the first step unmasks 1 token).

    Where the Euler sampler unmasks a random subset, this one commits first to the tokens the network is
    surest of, and later tokens are drawn given them: one chunk follows one plan rather than K independent
    draws of whatever each token's marginal allows.

    Args:
        posterior_logits: callable (x_t (B, K) in [0, V], t (B,) float32) -> logits (B, K, V).
        mask_token: V, the mask token's id.
        shape: (B, K).
        prefix: optional (tokens (B, K), mask (B, K) bool), known from the start and never redrawn.
        choice_anneal: scale the Gumbel noise of step i by 1 - i / steps (MaskGIT's annealed choice temperature):
            the first tokens, which commit the chunk to a mode, are chosen in proportion to their probability,
            the last ones greedily.
        choice_temperature: the scale of that Gumbel noise (1: chosen in proportion to p; MaskGIT uses 4.5): larger
            makes the first steps' choice of positions closer to random (the CTMC's own order), so the positions
            that split a chunk's modes are not all left for the last steps and drawn there together.
        record: optional (B, K, V) float32, filled in place with the logits each unmasked token was drawn from
            (for :meth:`~dfmp.train.tokenizers.Tokenizer.decode_local`); prefix rows are left as they were.
        grid: the steps' times, :data:`UNMASK_GRIDS` (``uniform``: t_i = i / steps).
        min_p: each draw leaves out the values below this fraction of its most probable one (:func:`_draw`; 0 =
            off); the confidence stays the drawn value's probability under the whole posterior.
        order: :data:`ORDERS`. ``draw``: the confidence is p(x̂), the drawn value's probability. That choice depends
            on the values drawn and so biases them: where a token's posterior gives a chunk's two modes 30 % and 70 %,
            the draws of the 70 % mode are the surer ones and are kept first, and the chunk follows the majority mode
            more often than 70 % (a test measures ~16 % for the minority with identical positions). ``peak``: the
            confidence is max_v p(v), the position's own sharpness, the same whatever was drawn: the order still
            commits the surest positions first, and every kept draw is an exact draw of its position's posterior
            given the tokens kept before, so a consistent posterior's modes keep their weights (as with the random
            order). A trained network is not that consistent: on avoid the peak order split 25/75 where the random
            order split 37/63 (BENCHMARKS 8e).
    Returns:
        x1 (B, K) int64 in [0, V).
    """
    if steps < 1:
        raise TrainError(f"steps must be >= 1, got {steps}")
    if temperature < 0:
        raise TrainError(f"temperature must be >= 0, got {temperature}")
    check_min_p(min_p)
    if order not in ORDERS:
        raise TrainError(f"order must be one of {ORDERS}, got {order!r}")
    x = torch.full(shape, mask_token, dtype=torch.long, device=device)
    x = clamp_prefix(x, prefix)
    free = torch.ones(shape, dtype=torch.bool, device=x.device) if prefix is None else ~prefix[1].to(torch.bool)
    target = unmask_schedule(free, steps, grid)
    times = unmask_times(steps, grid).tolist()
    for i in range(steps):
        masked = x == mask_token
        need = target[i] - (free & ~masked).sum(-1)  # (B,) tokens to unmask in this step
        if not bool((need > 0).any()):
            continue
        t = torch.full((shape[0],), times[i], device=x.device)
        logits = posterior_logits(x, t).float()
        last = i == steps - 1
        draw = _draw(logits, 0.0 if (last and last_argmax) else temperature, generator, min_p)  # (B, K)
        log_p = F.log_softmax(logits, dim=-1)
        conf = log_p.amax(dim=-1) if order == "peak" else log_p.gather(-1, draw.unsqueeze(-1)).squeeze(-1)
        noise = _gumbel(conf.shape, generator, conf.device) * choice_temperature * ((1.0 - i / steps) if choice_anneal else 1.0)
        conf = (conf + noise).masked_fill(~masked, -math.inf)
        rank = conf.argsort(dim=-1, descending=True).argsort(dim=-1)  # 0 = the most confident masked draw
        keep = masked & (rank < need[:, None])
        x = torch.where(keep, draw, x)
        if record is not None:
            record[keep] = logits[keep]
    return clamp_prefix(x, prefix)
