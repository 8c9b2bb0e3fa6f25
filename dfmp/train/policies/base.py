"""The policy contract shared by DFMP and the baselines.

Timeline (Diffusion Policy's convention), T_o = 2, T_p = 16, T_a = 8::

    observations  |o0 o1|
    predicted     |a0 a1 a2 ... a15|            T_p actions, a0 aligned with o0
    executed         |a1 ... a8|                T_a actions from index T_o - 1 (``action_start``)

A policy sees normalized actions in [-1, 1] and observation dicts as described in
:mod:`dfmp.train.networks.obs_encoder`. Subclasses implement ``loss(cond, action)`` and
``sample(cond, generator, **kw)`` on the condition vector; the observation encoder is built here.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from dfmp.train.errors import TrainError
from dfmp.train.networks.obs_encoder import ObsEncoder


@dataclass(frozen=True)
class PolicyShapes:
    """Sizes every policy is built for.

    obs_dim: D_o, state vector size; action_dim: D_a; T_o observation steps, T_p predicted steps,
    T_a executed steps (T_o - 1 + T_a <= T_p); cameras: names of image inputs; image_size (H, W) pixels.
    """

    obs_dim: int
    action_dim: int
    T_o: int
    T_p: int
    T_a: int
    cameras: tuple[str, ...] = ()
    image_size: tuple[int, int] = (96, 96)

    def __post_init__(self) -> None:
        for name in ("obs_dim", "action_dim", "T_o", "T_p", "T_a"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or value < 1:
                raise TrainError(f"PolicyShapes.{name} must be a positive int, got {value!r}")
        if self.T_o - 1 + self.T_a > self.T_p:
            raise TrainError(
                f"T_o - 1 + T_a must be <= T_p (executed steps lie inside the prediction), "
                f"got T_o={self.T_o}, T_a={self.T_a}, T_p={self.T_p}"
            )
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "image_size", tuple(int(s) for s in self.image_size))
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            raise TrainError(f"image_size must be (H, W) with both >= 8, got {self.image_size}")

    @property
    def action_start(self) -> int:
        """Index in the predicted chunk of the action for the latest observation (T_o - 1)."""
        return self.T_o - 1

    def to_json(self) -> dict:
        return {
            "obs_dim": int(self.obs_dim),
            "action_dim": int(self.action_dim),
            "T_o": int(self.T_o),
            "T_p": int(self.T_p),
            "T_a": int(self.T_a),
            "cameras": list(self.cameras),
            "image_size": list(self.image_size),
        }

    @classmethod
    def from_json(cls, data: dict) -> PolicyShapes:
        return cls(
            obs_dim=int(data["obs_dim"]),
            action_dim=int(data["action_dim"]),
            T_o=int(data["T_o"]),
            T_p=int(data["T_p"]),
            T_a=int(data["T_a"]),
            cameras=tuple(data.get("cameras", ())),
            image_size=tuple(data.get("image_size", (96, 96))),
        )


class Policy(nn.Module):
    """Base of every policy: owns ``obs_encoder`` (obs dict -> (B, cond_dim)) and the contract.

    ``config`` is a JSON-able dict; its ``"obs_encoder"`` section configures the encoder and its
    ``"unet"`` section the backbone (see :func:`dfmp.train.networks.unet1d.unet_from_config`).
    """

    name: ClassVar[str] = "base"
    CONFIG_KEYS: ClassVar[frozenset[str] | None] = None
    """Config keys this policy reads besides ``unet`` / ``obs_encoder``; others are refused.
    ``None``: the subclass validates its own keys (and the trainer offers it every default)."""
    SAMPLING_KEYS: ClassVar[frozenset[str]] = frozenset()
    """Config keys that only change inference (may be set on a loaded checkpoint, ``dfmp eval --set``)."""
    SHARED_KEYS: ClassVar[frozenset[str]] = frozenset({"unet", "obs_encoder"})
    SUPPORTS_PREFIX: ClassVar[bool] = False
    """True when the policy can continue a given plan: :meth:`prefix_from_actions` builds a prefix and
    ``sample(cond, prefix=...)`` keeps it (DFMP: its tokens are clamped at every Euler step). Deploy's
    ``prefix`` chunk switching needs it; a policy without it deploys with ``replace`` by default."""
    PREFIX_BY_DEFAULT: ClassVar[bool] = True
    """Whether ``--switch auto`` picks ``prefix`` for this policy when it supports it (flow: False)."""

    @classmethod
    def continues_plans(cls, config: dict, shapes: dict) -> bool:
        """Whether a checkpoint with this saved ``policy_config`` and ``shapes`` (``config.json``) can continue a
        plan, known before its weights load (deploy picks its chunk switching from it): :attr:`SUPPORTS_PREFIX`
        unless a subclass knows better (DFMP: not with a tokenizer whose tokens all describe the whole chunk)."""
        return bool(cls.SUPPORTS_PREFIX)

    def __init__(self, shapes: PolicyShapes, config: dict) -> None:
        super().__init__()
        self.shapes = shapes
        self.config = dict(config)
        if self.CONFIG_KEYS is not None:
            unknown = set(self.config) - self.CONFIG_KEYS - self.SHARED_KEYS
            if unknown:
                allowed = sorted(self.CONFIG_KEYS | self.SHARED_KEYS)
                raise TrainError(f"unknown {self.name} config keys {sorted(unknown)}; allowed: {allowed}")
        self.obs_encoder = ObsEncoder(
            shapes.obs_dim, shapes.T_o, shapes.cameras, shapes.image_size, dict(self.config.get("obs_encoder", {}))
        )
        self.cond_dim = self.obs_encoder.out_dim

    @staticmethod
    def check_config(cfg: dict) -> None:
        """Raise TrainError for a config value out of range; subclasses check their own keys."""

    def fit(self, actions: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Data-dependent initialisation before training; actions (N, T_p, D_a) normalized."""

    def checkpoint_config(self) -> dict:
        """The config that rebuilds this policy's exact module layout (saved in ``config.json``)."""
        return dict(self.config)

    @abstractmethod
    def loss(self, cond: Tensor, action: Tensor) -> Tensor:
        """Training loss (scalar) for cond (B, cond_dim) and normalized action (B, T_p, D_a)."""

    @abstractmethod
    def sample(self, cond: Tensor, generator: torch.Generator | None = None, **kw) -> Tensor:
        """Draw normalized action chunks (B, T_p, D_a) for cond (B, cond_dim)."""

    def check_action(self, action: Tensor) -> None:
        expect = (self.shapes.T_p, self.shapes.action_dim)
        if action.ndim != 3 or tuple(action.shape[1:]) != expect:
            raise TrainError(f"action must be (B, {expect[0]}, {expect[1]}), got {tuple(action.shape)}")

    def compute_loss(self, obs: dict[str, Tensor], action: Tensor) -> Tensor:
        """Scalar loss of a batch: obs dict, action (B, T_p, D_a) normalized; plus the encoder's auxiliary
        object-state loss where it has a head and the batch a target (see :mod:`~dfmp.train.networks.obs_encoder`)."""
        self.check_action(action)
        cond, image_feats = self.obs_encoder.encode(obs)
        loss = self.loss(cond, action)
        aux = self.obs_encoder.aux_loss(obs, image_feats) if image_feats is not None else None
        return loss if aux is None else loss + aux

    def forward(self, obs: dict[str, Tensor], action: Tensor) -> Tensor:
        """Same as :meth:`compute_loss` (so DistributedDataParallel can wrap a policy)."""
        return self.compute_loss(obs, action)

    def prefix_from_actions(self, actions: Tensor, known_steps: int) -> tuple[Tensor, Tensor]:
        """The prefix that makes :meth:`sample` continue ``actions`` (B, T_p, D_a, normalized) over its
        first ``known_steps`` steps. Only for policies with ``SUPPORTS_PREFIX``; others raise TrainError."""
        raise TrainError(f"the {self.name} policy cannot continue a plan (it has no prefix conditioning)")

    @torch.no_grad()
    def predict_normalized(self, obs: dict[str, Tensor], generator: torch.Generator | None = None, **kw) -> Tensor:
        """Sample normalized action chunks (B, T_p, D_a), float32, for an obs dict."""
        return self.sample(self.obs_encoder(obs), generator=generator, **kw).float()


def randn(shape: tuple[int, ...], like: Tensor, generator: torch.Generator | None) -> Tensor:
    """Standard normal noise of ``shape`` in float32 on ``like``'s device, from ``generator`` if given."""
    device = generator.device if generator is not None else like.device
    return torch.randn(shape, generator=generator, device=device, dtype=torch.float32).to(like.device)
