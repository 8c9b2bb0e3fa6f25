"""A decoded DFMP chunk low-passed in time (the ``decode_smooth`` sampling key).

The factorized posterior draws the tokens that one Euler step unmasks independently of each other, so a chunk
decoded from per-step tokens carries noise from row to row even where every draw lands in the same mode (the
local-mean decode removes the bin-to-bin part within a row, not the row-to-row part). A Gaussian of σ chunk steps
along time removes it and leaves the plan (which side, when the gripper closes) to the draws:

    a_s[t] = Σ_j g[j] · a[clip(t + j, 0, T_p - 1)],   g[j] ∝ exp(-j² / 2σ²),  |j| <= ceil(3σ) (capped at T_p - 1)

(edges replicate-padded; σ = 0 returns the chunk unchanged). With prefix inpainting the clamped rows are low-passed
too: they are history (bar the row at the takeover tick), and smoothing across them lets the first free rows continue
the executed plan instead of the clamped tokens' bin values (a quantization seam of up to half a bin). Measured (rank
profile, BENCHMARKS 8d): σ 1.5 took one chunk from 69 to 80 of 100 pick_place episodes and its boundary / interior jerk
from 9909 / 4966 to 1534 / 207 rad/s³. Imports: torch only.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def gaussian_in_time(chunk: Tensor, sigma: float) -> Tensor:
    """``chunk`` (B, T_p, D) smoothed along T_p by a Gaussian of ``sigma`` steps [chunk steps, >= 0], same shape and
    dtype. A constant row stays constant; the kernel's weights sum to 1."""
    if sigma <= 0 or chunk.shape[1] < 2:
        return chunk
    b, t, d = chunk.shape
    r = min(t - 1, math.ceil(3 * sigma))
    j = torch.arange(-r, r + 1, device=chunk.device, dtype=torch.float32)
    kernel = torch.exp(-0.5 * (j / sigma) ** 2)
    kernel = (kernel / kernel.sum()).to(chunk.dtype).view(1, 1, -1)
    x = chunk.transpose(1, 2).reshape(b * d, 1, t)
    x = torch.nn.functional.pad(x, (r, r), mode="replicate")
    return torch.nn.functional.conv1d(x, kernel).reshape(b, d, t).transpose(1, 2)
