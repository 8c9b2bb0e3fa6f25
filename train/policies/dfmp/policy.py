"""The DFMP policy: tokenized action chunks, a conditional 1-D U-Net over tokens, a CTMC sampler.

Pipeline (B batch, K tokens per chunk, V vocabulary, E embedding size)::

    action (B, T_p, D_a) --tokenizer.encode--> x1 (B, K) in [0, V)
    x_t ~ mixture path(x0, x1, t)  --embed--> (B, K, E) --U-Net(t, cond)--> logits (B, K, V)
    loss = generalized KL (or cross-entropy) against x1            (see train.policies.dfmp.flow)

    sample: x0 (uniform or mask) --10 Euler steps, last samples the posterior--> x1 --decode--> (B, T_p, D_a)

Config keys (all optional; unknown keys are refused):
    ``tokenizer`` ("bin"), ``vocab_size`` (256), ``tokenizer_options`` ({} e.g. {"steps": 400}),
    ``embed_dim`` (128), ``loss`` ("kl" | "ce"), ``source`` ("uniform" | "mask"),
    ``flow_steps`` (10), ``eps`` (1e-3, t ~ U[0, 1 - eps)), ``unet``, ``obs_encoder``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from train.errors import TrainError
from train.networks.unet1d import unet_from_config
from train.policies import register_policy
from train.policies.base import Policy, PolicyShapes
from train.policies.dfmp import flow
from train.tokenizers import Tokenizer, make_tokenizer

DEFAULTS: dict = {
    "tokenizer": "bin",
    "vocab_size": 256,
    "tokenizer_options": {},
    "embed_dim": 128,
    "loss": "kl",
    "source": "uniform",
    "flow_steps": 10,
    "eps": 1e-3,
}


@register_policy("dfmp")
class DFMPPolicy(Policy):
    """Discrete Flow Matching Policy over the tokens of a fitted :class:`~train.tokenizers.Tokenizer`."""

    CONFIG_KEYS = frozenset(DEFAULTS)

    def __init__(self, shapes: PolicyShapes, config: dict) -> None:
        super().__init__(shapes, {**DEFAULTS, **config})
        cfg = self.config
        if cfg["loss"] not in flow.LOSSES:
            raise TrainError(f"dfmp loss must be one of {flow.LOSSES}, got {cfg['loss']!r}")
        if cfg["source"] not in flow.SOURCES:
            raise TrainError(f"dfmp source must be one of {flow.SOURCES}, got {cfg['source']!r}")
        if int(cfg["flow_steps"]) < 1:
            raise TrainError(f"dfmp flow_steps must be >= 1, got {cfg['flow_steps']!r}")
        if not 0 < float(cfg["eps"]) < 1:
            raise TrainError(f"dfmp eps must lie in (0, 1), got {cfg['eps']!r}")
        self.tokenizer: Tokenizer = make_tokenizer(
            cfg["tokenizer"], int(cfg["vocab_size"]), shapes.action_dim, shapes.T_p, **dict(cfg["tokenizer_options"])
        )
        self.vocab_size = self.tokenizer.vocab_size
        self.num_tokens = self.tokenizer.num_tokens
        self.mask_source = cfg["source"] == "mask"
        states = self.vocab_size + int(self.mask_source)
        self.embed = nn.Embedding(states, int(cfg["embed_dim"]))
        self.net = unet_from_config(int(cfg["embed_dim"]), self.vocab_size, self.cond_dim, cfg)

    # --- training ------------------------------------------------------------------------------
    def fit(self, actions: np.ndarray) -> None:
        """Fit the tokenizer on normalized action chunks (N, T_p, D_a)."""
        self.tokenizer.fit(actions)

    def posterior_logits(self, x_t: Tensor, t: Tensor, cond) -> Tensor:
        """Logits (B, K, V) of p_{1|t}(. | x_t) for tokens x_t (B, K), t (B,), cond (B, cond_dim) or its cache."""
        return self.net(self.embed(x_t), t, cond)

    def loss(self, cond: Tensor, action: Tensor) -> Tensor:
        """Scalar DFMP loss for cond (B, cond_dim) and normalized action (B, T_p, D_a)."""
        x1 = self.tokenizer.encode(action)
        b = x1.shape[0]
        t = flow.sample_time(b, float(self.config["eps"]), device=x1.device)
        x0 = flow.sample_source(tuple(x1.shape), self.vocab_size, self.config["source"], device=x1.device)
        x_t = flow.sample_path(x0, x1, t)
        return flow.flow_loss(self.posterior_logits(x_t, t, cond), x1, x_t, t, self.config["loss"])

    # --- inference -----------------------------------------------------------------------------
    @torch.no_grad()
    def sample_tokens(
        self,
        cond: Tensor,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        prefix: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """Draw tokens (B, K) in [0, V) for cond (B, cond_dim) with ``steps`` Euler steps (default config).

        ``prefix`` = (tokens (B, K), mask (B, K) bool) clamps known tokens at every step.
        """
        cache = self.net.encode_cond(cond)
        shape = (cond.shape[0], self.num_tokens)
        x0 = flow.sample_source(shape, self.vocab_size, self.config["source"], generator, device=cond.device)
        if prefix is not None:
            prefix = (prefix[0].to(cond.device), prefix[1].to(cond.device))
        n = int(steps or self.config["flow_steps"])
        return flow.sample_tokens(lambda x, t: self.posterior_logits(x, t, cache), x0, n, generator, prefix)

    @torch.no_grad()
    def sample(
        self,
        cond: Tensor,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        prefix: tuple[Tensor, Tensor] | None = None,
        **kw,
    ) -> Tensor:
        """Normalized actions (B, T_p, D_a) for cond (B, cond_dim); see :meth:`sample_tokens`."""
        return self.tokenizer.decode(self.sample_tokens(cond, generator, steps, prefix))

    def prefix_from_actions(self, actions: Tensor, known_steps: int) -> tuple[Tensor, Tensor]:
        """Token prefix for inpainting: the tokens of ``actions`` (B, T_p, D_a) that describe steps
        [0, known_steps) -> (tokens (B, K), mask (B, K) bool). Chunk-level tokens (chunkvq,
        chunkperdimvq) are never clamped.

        ``actions`` must already be aligned with the new chunk: row t is the action planned for
        the new chunk's step t (e.g. the previous chunk shifted by the steps executed since), in
        normalized units. Pass the result as ``sample(cond, prefix=...)``.
        """
        if not 0 <= known_steps <= self.shapes.T_p:
            raise TrainError(f"known_steps must lie in [0, {self.shapes.T_p}], got {known_steps}")
        tokens = self.tokenizer.encode(actions)
        steps = self.tokenizer.token_steps().to(tokens.device)
        mask = ((steps >= 0) & (steps < known_steps)).expand_as(tokens)
        return tokens, mask
