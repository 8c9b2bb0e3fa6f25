"""The decoded chunk's low-pass in time (``dfmp.train.policies.dfmp.smoothing``)."""

from __future__ import annotations

import torch

from dfmp.train.policies.dfmp.smoothing import gaussian_in_time


def test_a_constant_chunk_and_sigma_zero_are_left_as_they_are():
    c = torch.full((2, 16, 3), 0.4)
    assert torch.allclose(gaussian_in_time(c, 2.0), c, atol=1e-6)
    x = torch.randn(2, 16, 3)
    assert gaussian_in_time(x, 0.0) is x
    one = torch.randn(2, 1, 3)
    assert gaussian_in_time(one, 1.0) is one


def test_a_ramp_keeps_its_slope_away_from_the_edges_and_noise_loses_its_high_frequencies():
    t = torch.arange(16, dtype=torch.float32)
    ramp = (0.05 * t - 0.3).view(1, 16, 1).repeat(1, 1, 2)
    out = gaussian_in_time(ramp, 1.0)   # kernel radius 3: rows 3..12 see no padding
    assert out.shape == ramp.shape and out.dtype == ramp.dtype
    assert torch.allclose(out[:, 3:13], ramp[:, 3:13], atol=1e-6)
    noise = torch.randn(64, 16, 2, generator=torch.Generator().manual_seed(0))
    smooth = gaussian_in_time(noise, 1.0)
    step = lambda x: (x[:, 1:] - x[:, :-1]).pow(2).mean()  # noqa: E731
    assert step(smooth) < 0.2 * step(noise)
    assert torch.allclose(smooth.mean(), noise.mean(), atol=0.05)   # weights sum to one


def test_the_kernel_is_capped_by_the_chunk_length():
    x = torch.randn(1, 4, 1)
    out = gaussian_in_time(x, 5.0)   # radius 15 capped at 3: padding never reaches past the chunk
    assert out.shape == x.shape and torch.isfinite(out).all()
    assert out.std() < x.std()
