"""Diffusion Policy baseline (Chi et al., 2023): DDPM with 100 steps, DDIM with fewer as an option.

The U-Net predicts the noise ε of ``x_k = sqrt(ᾱ_k)·a + sqrt(1 - ᾱ_k)·ε`` (squared-cosine β
schedule, samples clipped to [-1, 1]); the schedulers are diffusers' ``DDPMScheduler`` /
``DDIMScheduler``. The network's time input is k / num_train_steps in [0, 1).

Config keys: ``unet``, ``obs_encoder``, ``num_train_steps`` (100), ``inference_steps``
(100 for DDPM), ``scheduler`` (``"ddpm"`` or ``"ddim"``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from dfmp.train.errors import TrainError
from dfmp.train.networks.unet1d import unet_from_config
from dfmp.train.policies import register_policy
from dfmp.train.policies.base import Policy, PolicyShapes, randn

SCHEDULERS = ("ddpm", "ddim")


@register_policy("diffusion")
class DiffusionPolicy(Policy):
    """DDPM / DDIM over normalized action chunks (B, T_p, D_a)."""

    CONFIG_KEYS = frozenset({"num_train_steps", "inference_steps", "scheduler"})

    def __init__(self, shapes: PolicyShapes, config: dict) -> None:
        super().__init__(shapes, config)
        from diffusers import DDIMScheduler, DDPMScheduler

        self.num_train_steps = int(self.config.get("num_train_steps", 100))
        self.scheduler_name = str(self.config.get("scheduler", "ddpm"))
        if self.scheduler_name not in SCHEDULERS:
            raise TrainError(f"scheduler must be one of {SCHEDULERS}, got {self.scheduler_name!r}")
        default_steps = self.num_train_steps if self.scheduler_name == "ddpm" else 10
        self.inference_steps = int(self.config.get("inference_steps", default_steps))
        if not 1 <= self.inference_steps <= self.num_train_steps:
            raise TrainError(f"inference_steps must be in [1, {self.num_train_steps}], got {self.inference_steps}")
        kw = dict(
            num_train_timesteps=self.num_train_steps,
            beta_schedule="squaredcos_cap_v2",
            clip_sample=True,
            prediction_type="epsilon",
        )
        self.train_scheduler = DDPMScheduler(**kw)
        self.samplers = {"ddpm": DDPMScheduler(**kw), "ddim": DDIMScheduler(**kw, set_alpha_to_one=True)}
        self.net = unet_from_config(shapes.action_dim, shapes.action_dim, self.cond_dim, self.config)

    def loss(self, cond: Tensor, action: Tensor) -> Tensor:
        noise = torch.randn_like(action)
        k = torch.randint(0, self.num_train_steps, (action.shape[0],), device=action.device)
        noisy = self.train_scheduler.add_noise(action, noise, k)
        pred = self.net(noisy, k.float() / self.num_train_steps, cond)
        return F.mse_loss(pred.float(), noise)

    def sample(
        self,
        cond: Tensor,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        scheduler: str | None = None,
        **kw,
    ) -> Tensor:
        """cond (B, cond_dim) -> actions (B, T_p, D_a); ``steps`` / ``scheduler`` override the config."""
        name = scheduler or self.scheduler_name
        if name not in self.samplers:
            raise TrainError(f"scheduler must be one of {SCHEDULERS}, got {name!r}")
        sched = self.samplers[name]
        sched.set_timesteps(int(steps or (self.inference_steps if name == self.scheduler_name else 10)))
        cache = self.net.encode_cond(cond)
        b = cond.shape[0]
        x = randn((b, self.shapes.T_p, self.shapes.action_dim), cond, generator)
        for k in sched.timesteps:
            t = torch.full((b,), float(k) / self.num_train_steps, device=cond.device)
            eps = self.net(x, t, cache)
            x = sched.step(eps, k, x, generator=generator).prev_sample
        return x
