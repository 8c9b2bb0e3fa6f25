"""The DFMP policy: tokenized action chunks, a conditional 1-D U-Net over tokens, a CTMC sampler.

Pipeline (B batch, K tokens per chunk, V vocabulary, E embedding size)::

    action (B, T_p, D_a) --tokenizer.encode--> x1 (B, K) in [0, V)
    x_t ~ mixture path(x0, x1, t)  --embed--> U-Net(t, cond) --> logits (B, K, V)
    loss = generalized KL (or cross-entropy) against x1            (see dfmp.train.policies.dfmp.flow)

    sample: x0 (uniform or mask) --10 Euler steps, last samples the posterior--> x1 --decode--> (B, T_p, D_a)

Token layout on the U-Net's sequence axis (``token_layout``):

* ``step``: the G tokens of one time step share a position (tokens time-major, k = t G + g; bin,
  quantile, perdimvq have G = D_a, kdtree and vqvae G = 1). Token g has its own embedding table;
  the U-Net runs over T_p positions with G E input channels and G V output logits per position,
  as Diffusion Policy's U-Net runs over actions. Dimensions are told apart by channel, and a
  per-dimension tokenizer costs no more than a per-step one (T_p positions, not T_p D_a).
* ``sequence``: one position per token, plus a learned position embedding (K, E) so that the
  network can tell tokens apart (chunkvq, chunkperdimvq, whose tokens are not per step).
* ``spectral``: for a tokenizer whose positions are a transform of time (dct: frequencies), the ``step``
  layout's per-frequency embeddings are mapped to time by the transform's inverse (the DCT basis, fixed), the
  U-Net runs over the T_p time steps, as it does for actions, and its output is mapped back to frequencies
  for the logits. The U-Net's convolutions then see a smooth signal in time rather than neighbouring
  frequencies, which the ``step`` layout would convolve.
* ``auto`` (default): ``step`` where the tokenizer's tokens are grouped per position, else ``sequence``
  (``spectral`` only when asked; a checkpoint saves the layout it resolved to).

Config keys (all optional; unknown keys are refused):
    ``tokenizer`` ("bin"), ``vocab_size`` (256), ``tokenizer_options`` ({} e.g. {"steps": 400}),
    ``embed_dim`` (128, per token), ``token_layout`` ("auto" | "step" | "spectral" | "sequence"),
    ``loss`` ("kl" | "ce"), ``source`` ("mask" | "uniform"; mask: the best single chunks in the paper bench's ablation),
    ``flow_steps`` (10), ``jump`` ("euler" | "exact", the sampler's per-step jump probability),
    ``eps`` (1e-3, t ~ U[0, 1 - eps)), ``temperature`` (1.0: sampling temperature of every step,
    0 = greedy), ``last_argmax`` (False: the last step takes the posterior's mode instead of a draw),
    ``samples`` (1) and ``consensus`` (0 = samples // 2), see :func:`consensus_mean`, ``label_sigma`` (0:
    one-hot labels; > 0: cross-entropy against a Gaussian of that many bins around the true value, for ordinal
    tokenizers, so that a new input between two training inputs can land between their bins),
    ``loss_on`` ("all": every token's loss, as the paper | "masked": the mask tokens' only, mask source only — the
    sampler reads the posterior of masked positions alone, and a visible token's loss asks for the bin it shows),
    ``unmask`` ("auto": confidence from the mask source, else random | "random": the CTMC's Euler jumps |
    "confidence": the surest draws first, mask source only,
    :func:`~dfmp.train.policies.dfmp.flow.sample_tokens_confident` | "peak": the sharpest positions first, whatever
    was drawn there, mask source only: "confidence" without its bias towards a majority mode on a consistent posterior,
    though not on the trained avoid network, BENCHMARKS 8e), ``prefix_train`` (0: probability that a
    training row has the tokens of a random prefix of k in [1, T_p) steps clamped to the truth, as inpainting
    clamps the executed steps at inference; the loss then covers the other tokens only),
    ``choice_anneal`` (True: with confidence unmasking, anneal the choice noise to zero over the steps; the ablation's best rows),
    ``choice_temperature`` (1.0: the scale of that choice noise; larger: the first positions unmasked closer to a random
    choice, MaskGIT's choice temperature),
    ``unmask_grid`` ("uniform": with confidence unmasking, step i at t = i / n | "equal": at t = sqrt(i / n), the same
    number of tokens unmasked every step, :data:`~dfmp.train.policies.dfmp.flow.UNMASK_GRIDS`),
    ``decode_window`` ("auto": V // 8 bins for an ordinal tokenizer, else 0; 0: a token decodes to its bin; w > 0:
    to the posterior mean over the bins within ±w of the drawn one, :meth:`~dfmp.train.tokenizers.Tokenizer.decode_local`,
    ordinal tokenizers only: the draw picks the mode, the local mean removes the bin-to-bin noise of a draw within
    it; "mode": the mean over the drawn token's whole mode, :meth:`~dfmp.train.tokenizers.Tokenizer.decode_mode`;
    see :data:`AUTO_WINDOW_FRACTION`), ``min_p`` (0: off; > 0: every draw leaves out the values below this fraction
    of its most probable one, min-p sampling, :func:`~dfmp.train.policies.dfmp.flow._draw`),
    ``decode_smooth`` (1.5; 0: off; σ > 0 [chunk steps]: the decoded chunk low-passed in time by a Gaussian of σ steps,
    :func:`~dfmp.train.policies.dfmp.smoothing.gaussian_in_time`: the row-to-row noise of independent draws removed),
    ``prefix_sigma`` (0.05, normalized action units: how closely a draw of a tokenizer without per-step tokens, dct,
    is steered to match the plan's executed steps, :meth:`~dfmp.train.tokenizers.Tokenizer.prefix_guidance`),
    ``held_dims`` ([]: every action dimension is tokenized; a list of indices of D_a: these dimensions get no tokens
    and every chunk holds them at their training mean, for dimensions the demonstrations barely move, e.g. an
    end-effector action's quaternions on cup_stack, ranges 1e-4 to 0.054, 8 of 16 tokens per row: the tokenizer, the
    network's input and its logits then cover the other dimensions only),
    ``unet``, ``obs_encoder``. The sampling keys only change inference and may be overridden there.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from dfmp.train.errors import TrainError
from dfmp.train.networks.unet1d import TokenInputTable, WeightMemo, unet_from_config
from dfmp.train.policies import register_policy
from dfmp.train.policies.base import Policy, PolicyShapes
from dfmp.train.policies.dfmp import flow
from dfmp.train.policies.dfmp.defaults import DEFAULTS, SAMPLING_KEYS
from dfmp.train.policies.dfmp.smoothing import gaussian_in_time
from dfmp.train.tokenizers import TOKENIZERS, Tokenizer, make_tokenizer

LAYOUTS = ("auto", "step", "spectral", "sequence")
LOSS_ON = ("all", "masked")
"""Which tokens' losses a training step averages (``loss_on``)."""
AUTO_WINDOW_FRACTION = 8
"""``decode_window: auto`` = V // 8 bins (±1/16 of a dimension's range for bin). In the paper bench's single-chunk
ablation (rank profile, V = 64, 50 episodes each) the window took one chunk at temperature 1 from 8 / 50 to 33 / 50 on
pick_place and from 41 / 50 to 49 / 50 on avoid (±2: 22, 47; ±4: 28, 48; the whole vocabulary: 32, 47; the drawn
token's mode, ``"mode"``: 24, 49); a window, unlike the whole vocabulary's mean, never averages two values further
apart than it (a gripper's open and closed). At 100 episodes against flow on the same seeds: pick_place 58 vs 43
(paired difference +15 points, 95 % +2 to +27), avoid 98 vs 99."""
MAX_SAMPLES = 1024
"""Largest ``samples`` (chunks drawn per inference and voted on): refused above, before allocating."""


def consensus_mean(chunks: Tensor, keep: int) -> Tensor:
    """Mean of the ``keep`` chunks nearest the medoid of each group: (B, N, T_p, D_a) -> (B, T_p, D_a).

    The factorized posterior draws every token on its own, so one DFMP chunk carries independent
    per-token (per-bin) noise: jerky targets for the robot. N chunks for one observation cost little
    more than one at batch 1 (the weights are read once per step for the whole batch). Their medoid
    (least summed L2 distance to the others) lies in the mode most of them share, and averaging
    the ``keep`` chunks nearest it removes the token noise without averaging two modes together
    (a plain mean would). With a clamped prefix all N continue the same plan.
    """
    b, n = chunks.shape[:2]
    if not 1 <= keep <= n:
        raise TrainError(f"consensus must be in [1, samples = {n}], got {keep}")
    flat = chunks.reshape(b, n, -1).float()
    dist = torch.cdist(flat, flat)  # (B, N, N)
    medoid = dist.sum(-1).argmin(-1)  # (B,)
    near = dist[torch.arange(b), medoid].argsort(-1)[:, :keep]  # (B, keep), the medoid first
    return chunks[torch.arange(b)[:, None], near].mean(1)


def check_held_dims(held, action_dim: int) -> tuple[int, ...]:
    """``held_dims`` as a sorted tuple of distinct action dimensions, leaving at least one tokenized; else TrainError."""
    if isinstance(held, str | bytes) or not all(isinstance(d, int) and not isinstance(d, bool) for d in held):
        raise TrainError(f"dfmp held_dims is a list of action dimensions (whole numbers), got {held!r}")
    out = tuple(sorted(set(held)))
    if len(out) != len(held) or any(not 0 <= d < action_dim for d in out) or len(out) >= action_dim:
        raise TrainError(f"dfmp held_dims must be distinct dimensions of the {action_dim}-D action, in [0, {action_dim}), "
                         f"leaving at least one tokenized; got {list(held)}")
    return out


def step_groups(tokenizer: Tokenizer) -> int | None:
    """G when the tokenizer's K tokens are G per position of T_p, position-major (token k sits at position
    k // G: the step it describes for bin, its frequency for dct), else None."""
    k, horizon = tokenizer.num_tokens, tokenizer.horizon
    if k % horizon:
        return None
    groups = k // horizon
    return groups if torch.equal(tokenizer.token_positions(), torch.arange(k) // groups) else None


def prefix_mode(tokenizer: Tokenizer) -> str | None:
    """``clamp`` when some tokens describe single steps (inpainting clamps them), ``guide`` when the tokenizer
    steers draws towards a prefix instead (:attr:`~dfmp.train.tokenizers.Tokenizer.guides_prefix`), else None."""
    if bool((tokenizer.token_steps() >= 0).any()):
        return "clamp"
    return "guide" if tokenizer.guides_prefix else None


@register_policy("dfmp")
class DFMPPolicy(Policy):
    """Discrete Flow Matching Policy over the tokens of a fitted :class:`~dfmp.train.tokenizers.Tokenizer`."""

    CONFIG_KEYS = frozenset(DEFAULTS)
    SAMPLING_KEYS = SAMPLING_KEYS
    SUPPORTS_PREFIX = True

    def __init__(self, shapes: PolicyShapes, config: dict) -> None:
        super().__init__(shapes, {**DEFAULTS, **config})
        self.check_config(self.config)
        cfg = self.config
        held = check_held_dims(cfg["held_dims"], shapes.action_dim)
        self.held = held
        """Action dimensions held at their training mean (``held_dims``), not tokenized."""
        self.register_buffer("kept", torch.tensor([d for d in range(shapes.action_dim) if d not in held]),
                             persistent=False)
        if held:
            self.register_buffer("held_value", torch.zeros(len(held)))  # normalized units; set by fit, saved
        self.tokenizer: Tokenizer = make_tokenizer(
            cfg["tokenizer"], int(cfg["vocab_size"]), len(self.kept), shapes.T_p, **dict(cfg["tokenizer_options"])
        )
        self.vocab_size = self.tokenizer.vocab_size
        self.num_tokens = self.tokenizer.num_tokens
        self.mask_source = cfg["source"] == "mask"
        self.layout = self._resolve_layout(cfg["token_layout"])
        self.prefix_mode = prefix_mode(self.tokenizer)
        """How a plan is continued: ``clamp`` (per-step tokens), ``guide`` (dct), or None (cannot)."""
        self.supports_prefix = self.prefix_mode is not None
        if float(cfg["prefix_train"]) > 0 and self.prefix_mode != "clamp":
            raise TrainError(f"prefix_train > 0 clamps the tokens of a chunk's first steps; tokenizer {cfg['tokenizer']!r} "
                             "has no per-step tokens (every token describes the whole chunk)")
        if float(cfg["label_sigma"]) > 0 and not (self.tokenizer.ordinal and cfg["loss"] == "ce"):
            raise TrainError(f"label_sigma > 0 smooths cross-entropy labels over neighbouring bins: it needs loss 'ce' "
                             f"and an ordinal tokenizer (bin, quantile), got loss {cfg['loss']!r} and tokenizer {cfg['tokenizer']!r}")
        states = self.vocab_size + int(self.mask_source)
        embed_dim = int(cfg["embed_dim"])
        if self.layout in ("step", "spectral"):
            self.groups = step_groups(self.tokenizer)
            self.embed = nn.Embedding(self.groups * states, embed_dim)  # one table per token of a step
            self.register_buffer("group_offset", torch.arange(self.groups) * states, persistent=False)
            self.net = unet_from_config(self.groups * embed_dim, self.groups * self.vocab_size, self.cond_dim, cfg)
        else:
            self.groups = 1
            self.embed = nn.Embedding(states, embed_dim)
            self.position = nn.Parameter(torch.randn(self.num_tokens, embed_dim) * 0.1)
            self.net = unet_from_config(embed_dim, self.vocab_size, self.cond_dim, cfg)
        self._table_memo = WeightMemo(capacity=1)  # input_table at inference, while the weights stay

    @classmethod
    def continues_plans(cls, config: dict, shapes: dict) -> bool:
        """Whether its tokenizer has per-step tokens to clamp (bin, quantile, kdtree, ...; not dct or chunkvq)."""
        cfg = {**DEFAULTS, **config}
        tok = make_tokenizer(cfg["tokenizer"], int(cfg["vocab_size"]), int(shapes["action_dim"]), int(shapes["T_p"]),
                             **dict(cfg["tokenizer_options"]))
        return prefix_mode(tok) is not None

    @staticmethod
    def check_config(cfg: dict) -> None:
        """Raise TrainError for a config value out of range (also used when sampling keys change)."""
        if cfg["loss"] not in flow.LOSSES:
            raise TrainError(f"dfmp loss must be one of {flow.LOSSES}, got {cfg['loss']!r}")
        if cfg["source"] not in flow.SOURCES:
            raise TrainError(f"dfmp source must be one of {flow.SOURCES}, got {cfg['source']!r}")
        if cfg["jump"] not in flow.JUMPS:
            raise TrainError(f"dfmp jump must be one of {flow.JUMPS}, got {cfg['jump']!r}")
        if int(cfg["flow_steps"]) < 1:
            raise TrainError(f"dfmp flow_steps must be >= 1, got {cfg['flow_steps']!r}")
        if not 0 <= float(cfg["temperature"]) < math.inf:  # NaN fails too
            raise TrainError(f"dfmp temperature must be a finite number >= 0, got {cfg['temperature']!r}")
        if not 0 <= float(cfg["min_p"]) < 1:  # NaN fails too
            raise TrainError(f"dfmp min_p is a fraction in [0, 1) of a draw's most probable value, got {cfg['min_p']!r}")
        if not 0 <= float(cfg["decode_smooth"]) < math.inf:  # NaN fails too
            raise TrainError(f"dfmp decode_smooth is a Gaussian's σ in chunk steps, a finite number >= 0 (0: off), "
                             f"got {cfg['decode_smooth']!r}")
        if not 0 < float(cfg["eps"]) < 1:
            raise TrainError(f"dfmp eps must lie in (0, 1), got {cfg['eps']!r}")
        if cfg["unmask"] not in ("auto", *flow.UNMASKS):
            raise TrainError(f"dfmp unmask must be one of {('auto', *flow.UNMASKS)}, got {cfg['unmask']!r}")
        if cfg["unmask"] in flow.ORDER_OF_UNMASK and cfg["source"] != "mask":
            raise TrainError(f"dfmp unmask {cfg['unmask']!r} orders the unmasking of mask tokens: it needs source 'mask', "
                             f"got {cfg['source']!r}")
        if not 0 < float(cfg["prefix_sigma"]) < math.inf:
            raise TrainError(f"dfmp prefix_sigma must be a finite number > 0 [normalized action units], got {cfg['prefix_sigma']!r}")
        if not 0 <= float(cfg["prefix_train"]) <= 1:
            raise TrainError(f"dfmp prefix_train is a probability in [0, 1], got {cfg['prefix_train']!r}")
        if not float(cfg["label_sigma"]) >= 0:
            raise TrainError(f"dfmp label_sigma [bins] must be >= 0, got {cfg['label_sigma']!r}")
        if cfg["loss_on"] not in LOSS_ON:
            raise TrainError(f"dfmp loss_on must be one of {LOSS_ON}, got {cfg['loss_on']!r}")
        if cfg["loss_on"] == "masked" and cfg["source"] != "mask":
            raise TrainError(f"dfmp loss_on 'masked' counts the loss of mask tokens: it needs source 'mask', "
                             f"got {cfg['source']!r}")
        if not 0 <= float(cfg["choice_temperature"]) < math.inf:  # NaN fails too
            raise TrainError(f"dfmp choice_temperature scales the choice noise of confidence unmasking, a finite "
                             f"number >= 0, got {cfg['choice_temperature']!r}")
        if cfg["unmask_grid"] not in flow.UNMASK_GRIDS:
            raise TrainError(f"dfmp unmask_grid is one of {flow.UNMASK_GRIDS}, got {cfg['unmask_grid']!r}")
        window = cfg["decode_window"]
        if window != "auto":
            if window != "mode" and (isinstance(window, bool) or not isinstance(window, int) or window < 0):
                raise TrainError(f"dfmp decode_window is 'auto', 'mode' or a whole number of bins >= 0, got {window!r}")
            if window != 0 and not TOKENIZERS.get(cfg["tokenizer"]).ordinal:
                raise TrainError(f"dfmp decode_window {window!r} averages neighbouring bins: it needs an ordinal "
                                 f"tokenizer (bin, quantile, dct), got {cfg['tokenizer']!r}")
        if int(cfg["samples"]) > MAX_SAMPLES:
            raise TrainError(f"dfmp samples must be <= {MAX_SAMPLES} (one network batch per chunk), got {cfg['samples']!r}")
        if int(cfg["samples"]) < 1 or not 0 <= int(cfg["consensus"]) <= int(cfg["samples"]):
            raise TrainError(f"dfmp needs samples >= 1 and 0 <= consensus <= samples, got samples={cfg['samples']!r}, "
                             f"consensus={cfg['consensus']!r}")

    @property
    def decode_window(self) -> int | str:
        """The decode in effect: a local-mean window [bins] (0: each token decodes to its bin) or ``"mode"`` (the
        mean over the drawn token's mode); ``auto`` = V // 8 for an ordinal tokenizer (bin, quantile, dct) and 0
        for the others."""
        w = self.config["decode_window"]
        if w == "auto":
            return self.vocab_size // AUTO_WINDOW_FRACTION if self.tokenizer.ordinal else 0
        return w if w == "mode" else int(w)

    @property
    def unmask(self) -> str:
        """The sampler in effect: ``unmask``, with ``auto`` = ``confidence`` from the mask source, else ``random``."""
        u = self.config["unmask"]
        return u if u != "auto" else ("confidence" if self.config["source"] == "mask" else "random")

    def _resolve_layout(self, layout: str) -> str:
        if layout not in LAYOUTS:
            raise TrainError(f"dfmp token_layout must be one of {LAYOUTS}, got {layout!r}")
        grouped = step_groups(self.tokenizer) is not None
        if layout == "spectral":
            basis = self.tokenizer.time_basis()
            if basis is None or not grouped or tuple(basis.shape) != (self.tokenizer.horizon, self.tokenizer.horizon):
                raise TrainError(f"dfmp token_layout 'spectral' needs a tokenizer whose positions are a transform of "
                                 f"time (dct); {self.tokenizer.name!r} has none")
            return layout
        if layout == "step" and not grouped:
            raise TrainError(
                f"dfmp token_layout 'step' needs tokens grouped per time step; {self.tokenizer.name}'s "
                f"{self.num_tokens} tokens describe the whole chunk; use 'sequence' or 'auto'"
            )
        return "step" if layout == "auto" and grouped else ("sequence" if layout == "auto" else layout)

    # --- training ------------------------------------------------------------------------------
    def fit(self, actions: np.ndarray) -> None:
        """Fit the tokenizer on normalized action chunks (N, T_p, D_a) (and the held dimensions' means)."""
        a = torch.as_tensor(np.asarray(actions, dtype=np.float32))
        self.tokenizer.fit(a[..., self.kept.cpu()])
        if self.held:
            self.held_value.copy_(a[..., list(self.held)].reshape(-1, len(self.held)).mean(0))

    def _tokenized(self, action: Tensor) -> Tensor:
        """(..., D_a) -> (..., D_a - len(held_dims)): the dimensions that have tokens."""
        return action if not self.held else action.index_select(-1, self.kept.to(action.device))

    def _with_held(self, kept: Tensor) -> Tensor:
        """(B, T_p, D_a - len(held_dims)) decoded actions -> (B, T_p, D_a), the held dimensions at their mean."""
        if not self.held:
            return kept
        out = kept.new_empty((*kept.shape[:-1], self.shapes.action_dim))
        out[..., self.kept.to(kept.device)] = kept
        out[..., list(self.held)] = self.held_value.to(kept.dtype)
        return out

    def posterior_logits(self, x_t: Tensor, t: Tensor, cond, table: TokenInputTable | None = None) -> Tensor:
        """Logits (B, K, V) of p_{1|t}(. | x_t) for tokens x_t (B, K), t (B,), cond (B, cond_dim) or its cache.

        ``table`` (``step`` layout, from :meth:`input_table`): the embedding and the U-Net's first layer
        as table lookups (same logits up to float rounding, far fewer operations per step)."""
        b = x_t.shape[0]
        if self.layout == "spectral":
            steps = x_t.reshape(b, -1, self.groups) + self.group_offset  # (B, F, G) rows of the tables
            h = self.embed(steps).reshape(b, steps.shape[1], -1)  # (B, F, G E) per frequency
            basis = self.tokenizer.time_basis().to(h.dtype)  # (F, T_p)
            out = self.net(torch.einsum("ft,bfc->btc", basis, h), t, cond)  # (B, T_p, G V) in time
            return torch.einsum("ft,btc->bfc", basis.to(out.dtype), out).reshape(b, self.num_tokens, self.vocab_size)
        if self.layout == "step":
            if table is not None:
                h = table.first_layer(x_t.reshape(b, -1, self.groups))
            else:
                steps = x_t.reshape(b, -1, self.groups) + self.group_offset  # (B, T_p, G) rows of the tables
                h = self.embed(steps).reshape(b, steps.shape[1], -1)  # (B, T_p, G E)
            return self.net(h, t, cond).reshape(b, self.num_tokens, self.vocab_size)
        return self.net(self.embed(x_t) + self.position, t, cond)

    def input_table(self) -> TokenInputTable | None:
        """The ``step`` layout's token embeddings folded into the U-Net's first layer
        (:meth:`~dfmp.train.networks.unet1d.ConditionalUnet1D.token_input_table`), None for ``sequence``
        (its position embedding makes the input depend on more than the token). At inference (autograd off)
        it is kept until the embedding or first-layer weights change (:class:`WeightMemo`)."""
        if self.layout != "step":
            return None
        first = self.net.down[0][0]
        weights = (self.embed.weight, *first.blocks[0][0].parameters(), *first.residual.parameters())
        return self._table_memo.get(None, weights, lambda: self.net.token_input_table(
            self.embed.weight.reshape(self.groups, -1, self.embed.embedding_dim)))

    def loss(self, cond: Tensor, action: Tensor) -> Tensor:
        """Scalar DFMP loss for cond (B, cond_dim) and normalized action (B, T_p, D_a)."""
        action = self._tokenized(action)
        x1 = self.tokenizer.encode(action)
        b = x1.shape[0]
        t = flow.sample_time(b, float(self.config["eps"]), device=x1.device)
        x0 = flow.sample_source(tuple(x1.shape), self.vocab_size, self.config["source"], device=x1.device)
        x_t = flow.sample_path(x0, x1, t)
        known = self._training_prefix(b, x1.device)
        if known is not None:
            x_t = torch.where(known, x1, x_t)
        if self.config["loss_on"] == "masked":  # the visible tokens (given, or clamped) carry no loss
            known = x_t != self.vocab_size
        # the step layout's first layer as lookup tables (computed afresh from the weights, with autograd): the same
        # logits and gradients as the embeddings through the first convolution, whose G·E·k-deep products per step
        # (G·E = 2048 channels at 16-D actions) cost the most of a training step (python -m dfmp.bench train)
        logits = self.posterior_logits(x_t, t, cond, self.input_table())
        sigma = float(self.config["label_sigma"])
        if sigma > 0:  # cross-entropy against smoothed labels (loss "ce", ordinal tokenizer: checked at construction)
            per_token = flow.soft_cross_entropy_loss(logits, self.tokenizer.soft_targets(action, sigma))
        else:
            per_token = flow.token_loss(logits, x1, x_t, t, self.config["loss"])
        if known is None:
            return per_token.mean()
        free = (~known).float()
        return (per_token * free).sum() / free.sum().clamp_min(1.0)

    def _training_prefix(self, batch: int, device) -> Tensor | None:
        """(B, K) bool, the tokens clamped to the truth in training (``prefix_train``), or None: each row with
        probability ``prefix_train`` gets the tokens of its first k ~ U{1, ..., T_p - 1} steps."""
        p = float(self.config["prefix_train"])
        if p <= 0 or self.shapes.T_p < 2:
            return None
        rows = torch.rand(batch, device=device) < p
        k = torch.randint(1, self.shapes.T_p, (batch,), device=device)
        steps = self.tokenizer.token_steps().to(device)
        return rows[:, None] & (steps[None, :] >= 0) & (steps[None, :] < k[:, None])

    # --- inference -----------------------------------------------------------------------------
    @torch.no_grad()
    def sample_tokens(
        self,
        cond: Tensor,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        prefix: tuple[Tensor, Tensor] | None = None,
        temperature: float | None = None,
        last_argmax: bool | None = None,
        record: Tensor | None = None,
    ) -> Tensor:
        """Draw tokens (B, K) in [0, V) for cond (B, cond_dim) with ``steps`` Euler steps (default config).

        ``prefix`` (from :meth:`prefix_from_actions`) = (tokens (B, K), mask (B, K) bool) clamps known tokens at
        every step; for a ``guide`` tokenizer (actions (B, T_p, D_a), known rows (B, T_p) bool) it adds the
        tokenizer's :meth:`~dfmp.train.tokenizers.Tokenizer.prefix_guidance` to every step's logits instead.
        ``temperature`` / ``last_argmax`` override the config's sampling settings. ``record`` (B, K, V) float32, if
        given, is filled with the logits each token was drawn from (rows of clamped tokens are left as they were).
        """
        cache = self.net.encode_cond(cond)
        table = self.input_table()  # kept while the weights stay (inference): saves ~40 % of every step
        shape = (cond.shape[0], self.num_tokens)
        x0 = flow.sample_source(shape, self.vocab_size, self.config["source"], generator, device=cond.device)
        logits_of = lambda x, t: self.posterior_logits(x, t, cache, table)  # noqa: E731
        if prefix is not None:
            prefix = (prefix[0].to(cond.device), prefix[1].to(cond.device))
            if self.prefix_mode == "guide":
                actions, known, sigma = prefix[0], prefix[1], float(self.config["prefix_sigma"])
                prefix = None

                def logits_of(x: Tensor, t: Tensor) -> Tensor:
                    lg = self.posterior_logits(x, t, cache, table).float()
                    return lg + self.tokenizer.prefix_guidance(x, lg, actions, known, sigma)
        n = int(steps or self.config["flow_steps"])
        temperature = float(self.config["temperature"] if temperature is None else temperature)
        last_argmax = bool(self.config["last_argmax"] if last_argmax is None else last_argmax)
        if self.unmask in flow.ORDER_OF_UNMASK:
            return flow.sample_tokens_confident(logits_of, self.vocab_size, shape, n, generator, prefix, temperature,
                                                last_argmax, device=cond.device,
                                                choice_anneal=bool(self.config["choice_anneal"]), record=record,
                                                grid=self.config["unmask_grid"], min_p=float(self.config["min_p"]),
                                                order=flow.ORDER_OF_UNMASK[self.unmask],
                                                choice_temperature=float(self.config["choice_temperature"]))
        return flow.sample_tokens(
            logits_of, x0, n, generator, prefix, jump=self.config["jump"],
            temperature=temperature, last_argmax=last_argmax, record=record, min_p=float(self.config["min_p"]),
        )

    def _draw_chunks(self, cond: Tensor, generator, steps, prefix, temperature, last_argmax) -> Tensor:
        """Sampled tokens decoded to normalized actions (B, T_p, D_a), through ``decode_window``, then low-passed in
        time by ``decode_smooth``."""
        return gaussian_in_time(self._with_held(self._decode_draw(cond, generator, steps, prefix, temperature, last_argmax)),
                                float(self.config["decode_smooth"]))

    def _decode_draw(self, cond: Tensor, generator, steps, prefix, temperature, last_argmax) -> Tensor:
        window = self.decode_window
        if window == 0:
            return self.tokenizer.decode(self.sample_tokens(cond, generator, steps, prefix, temperature, last_argmax))
        record = torch.full((cond.shape[0], self.num_tokens, self.vocab_size), math.nan, device=cond.device)
        tokens = self.sample_tokens(cond, generator, steps, prefix, temperature, last_argmax, record=record)
        if window == "mode":
            return self.tokenizer.decode_mode(tokens, record)
        return self.tokenizer.decode_local(tokens, record, window)

    @torch.no_grad()
    def sample(
        self,
        cond: Tensor,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        prefix: tuple[Tensor, Tensor] | None = None,
        temperature: float | None = None,
        last_argmax: bool | None = None,
        **kw,
    ) -> Tensor:
        """Normalized actions (B, T_p, D_a) for cond (B, cond_dim); see :meth:`sample_tokens`.

        With ``samples`` N > 1 (config or keyword) N chunks are drawn per observation in one batch and
        reduced by :func:`consensus_mean` over ``consensus`` of them (0: N // 2).
        """
        n = int(kw.get("samples") or self.config["samples"])
        if n == 1:
            return self._draw_chunks(cond, generator, steps, prefix, temperature, last_argmax)
        keep = int(kw.get("consensus") or self.config["consensus"]) or max(1, n // 2)
        rep = cond.repeat_interleave(n, dim=0)
        if prefix is not None:
            prefix = (prefix[0].repeat_interleave(n, dim=0), prefix[1].repeat_interleave(n, dim=0))
        chunks = self._draw_chunks(rep, generator, steps, prefix, temperature, last_argmax)
        return consensus_mean(chunks.reshape(cond.shape[0], n, *chunks.shape[1:]), keep)

    def prefix_from_actions(self, actions: Tensor, known_steps: int) -> tuple[Tensor, Tensor]:
        """Token prefix for inpainting: the tokens of ``actions`` (B, T_p, D_a) that describe steps
        [0, known_steps) -> (tokens (B, K), mask (B, K) bool). Chunk-level tokens (chunkvq,
        chunkperdimvq) are never clamped. A ``guide`` tokenizer (dct) gets (actions (B, T_p, D_a), known
        rows (B, T_p) bool) for its guidance instead.

        ``actions`` must already be aligned with the new chunk: row t is the action planned for
        the new chunk's step t (e.g. the previous chunk shifted by the steps executed since), in
        normalized units. Pass the result as ``sample(cond, prefix=...)``.
        """
        if not 0 <= known_steps <= self.shapes.T_p:
            raise TrainError(f"known_steps must lie in [0, {self.shapes.T_p}], got {known_steps}")
        actions = self._tokenized(actions)
        if self.prefix_mode == "guide":
            known = (torch.arange(self.shapes.T_p, device=actions.device) < known_steps).expand(actions.shape[0], -1)
            return actions.float(), known
        tokens = self.tokenizer.encode(actions)
        steps = self.tokenizer.token_steps().to(tokens.device)
        mask = ((steps >= 0) & (steps < known_steps)).expand_as(tokens)
        return tokens, mask
