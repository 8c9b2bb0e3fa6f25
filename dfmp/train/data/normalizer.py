"""Min/max normalizer to [-1, 1], a module whose statistics travel with the checkpoint.

``normalize(x) = 2·(x - min)/(max - min) - 1`` per feature. :meth:`MinMaxNormalizer.fit` widens a
feature whose range in the data is below ``min_range`` (default :data:`MIN_FIT_RANGE`, in the data's
units: rad, m, gripper fraction) to that range around its centre, so a feature that is constant up to
numerical noise (a wrist joint the IK never turns, a block's quaternion) is not blown up into [-1, 1]:
with the raw range, 1e-4 rad of tracking error on a joint whose range in the demonstrations was 5e-6 rad
normalizes to 40, far outside anything the network saw. Stored ranges below ``1e-6`` map to 0.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from dfmp.train.errors import TrainError

MIN_RANGE = 1e-6
MIN_FIT_RANGE = 1e-2
"""Smallest per-feature range [data units] :meth:`MinMaxNormalizer.fit` keeps (0.01 rad ≈ 6 mm at 0.6 m reach)."""


class MinMaxNormalizer(nn.Module):
    """Per-feature min/max scaling of (..., D) arrays or tensors; ``min``/``max`` buffers of shape (D,)."""

    def __init__(self, minimum: np.ndarray | list[float], maximum: np.ndarray | list[float]) -> None:
        super().__init__()
        lo = torch.as_tensor(np.asarray(minimum, dtype=np.float32))
        hi = torch.as_tensor(np.asarray(maximum, dtype=np.float32))
        if lo.ndim != 1 or lo.shape != hi.shape:
            raise TrainError(f"min and max must be 1-D of equal length, got {tuple(lo.shape)} and {tuple(hi.shape)}")
        if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()) or bool((hi < lo).any()):
            raise TrainError(f"min/max must be finite with max >= min, got min={lo.tolist()} max={hi.tolist()}")
        self.register_buffer("min", lo)
        self.register_buffer("max", hi)

    @classmethod
    def fit(cls, data: np.ndarray, min_range: float = MIN_FIT_RANGE) -> MinMaxNormalizer:
        """Stats from data (N, D) (or (N, ..., D)); ranges below ``min_range`` are widened to it around
        their centre (module docstring); NaN/Inf raise."""
        flat = np.asarray(data, dtype=np.float64).reshape(-1, np.asarray(data).shape[-1])
        if not np.isfinite(flat).all():
            raise TrainError("cannot fit a normalizer on data with NaN or Inf")
        if min_range < 0:
            raise TrainError(f"min_range must be >= 0, got {min_range}")
        lo, hi = flat.min(axis=0), flat.max(axis=0)
        pad = np.maximum(min_range - (hi - lo), 0.0) / 2
        return cls(lo - pad, hi + pad)

    @property
    def dim(self) -> int:
        return int(self.min.shape[0])

    def _scale(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.min.cpu().numpy(), self.max.cpu().numpy()
        rng = hi - lo
        ok = rng >= MIN_RANGE
        return lo + np.where(ok, rng / 2, 0.0), np.where(ok, rng / 2, 1.0)

    def normalize(self, x: np.ndarray | Tensor) -> np.ndarray | Tensor:
        """Robot units (..., D) -> [-1, 1] (same type as input)."""
        center, half = self._scale()
        self._check(x)
        if isinstance(x, Tensor):
            return (x - torch.as_tensor(center, dtype=x.dtype, device=x.device)) / torch.as_tensor(
                half, dtype=x.dtype, device=x.device
            )
        return ((np.asarray(x, dtype=np.float32) - center) / half).astype(np.float32)

    def unnormalize(self, x: np.ndarray | Tensor) -> np.ndarray | Tensor:
        """[-1, 1] (..., D) -> robot units (same type as input)."""
        center, half = self._scale()
        self._check(x)
        if isinstance(x, Tensor):
            return x * torch.as_tensor(half, dtype=x.dtype, device=x.device) + torch.as_tensor(
                center, dtype=x.dtype, device=x.device
            )
        return (np.asarray(x, dtype=np.float32) * half + center).astype(np.float32)

    def _check(self, x: np.ndarray | Tensor) -> None:
        if x.shape[-1] != self.dim:
            raise TrainError(f"normalizer expects last dimension {self.dim}, got shape {tuple(x.shape)}")

    def to_json(self) -> dict:
        return {"min": [float(v) for v in self.min.tolist()], "max": [float(v) for v in self.max.tolist()]}

    @classmethod
    def from_json(cls, data: dict) -> MinMaxNormalizer:
        return cls(data["min"], data["max"])
