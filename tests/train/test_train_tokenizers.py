"""Tokenizers: properties from their definitions (bins, quantiles, KD-tree leaves, VQ training),
state round trips through safetensors, and clear errors for bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file, save_file

from dfmp.train.errors import TokenizerError
from dfmp.train.tokenizers import TOKENIZERS, available_tokenizers, make_tokenizer, tokenizer_from_config
from dfmp.train.tokenizers.base import mode_bins

ALL = ["bin", "quantile", "dct", "kdtree", "vqvae", "perdimvq", "chunkvq", "chunkperdimvq"]
VQ = ["vqvae", "perdimvq", "chunkvq", "chunkperdimvq"]
FAST_VQ = {"steps": 60, "batch_size": 128}


def smooth_chunks(n: int, horizon: int, dim: int, seed: int = 0) -> np.ndarray:
    """Action chunks (n, horizon, dim) in [-1, 1]: sinusoids with random phase/frequency plus noise."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, horizon)[None, :, None]
    phase = rng.uniform(0, 2 * np.pi, (n, 1, dim))
    freq = rng.uniform(0.3, 1.0, (n, 1, dim))
    x = 0.8 * np.sin(2 * np.pi * freq * t + phase) + 0.05 * rng.standard_normal((n, horizon, dim))
    return np.clip(x, -1, 1).astype(np.float32)


def test_registry_holds_the_eight_and_refuses_unknown_names():
    assert sorted(available_tokenizers()) == sorted(ALL)
    with pytest.raises(TokenizerError, match="unknown tokenizer 'nope'; known: .*kdtree"):
        make_tokenizer("nope", 16, 2, 8)


def test_tokens_per_chunk_and_token_steps():
    horizon, dim = 8, 3
    expected_k = {"bin": 24, "quantile": 24, "dct": 24, "kdtree": 8, "vqvae": 8, "perdimvq": 24, "chunkvq": 1, "chunkperdimvq": 3}
    for name, k in expected_k.items():
        tok = make_tokenizer(name, 16, dim, horizon)
        assert tok.tokens_per_chunk(horizon) == k == tok.num_tokens, name
        steps = tok.token_steps()
        assert steps.shape == (k,)
        if name.startswith("chunk") or name == "dct":
            assert (steps == -1).all()
        else:
            assert steps.min() == 0 and steps.max() == horizon - 1 and (steps.diff() >= 0).all()


@settings(max_examples=12, deadline=None, derandomize=True)
@given(
    vocab=st.integers(2, 300),
    dim=st.integers(1, 4),
    seed=st.integers(0, 10_000),
    scale=st.floats(0.01, 1.0),
)
def test_bin_round_trip_within_half_a_bin(vocab, dim, seed, scale):
    data = smooth_chunks(40, 6, dim, seed) * scale
    tok = make_tokenizer("bin", vocab, dim, 6).fit(data)
    x = torch.from_numpy(data)
    err = (tok.decode(tok.encode(x)) - x).abs()
    half_bin = (tok.high - tok.low) / (2 * vocab)
    assert (err <= half_bin * (1 + 1e-4) + 1e-7).all()


def test_bin_soft_targets_are_gaussians_centred_on_the_continuous_value():
    data = smooth_chunks(40, 6, 2, seed=3)
    tok = make_tokenizer("bin", 32, 2, 6).fit(data)
    x = torch.from_numpy(data)
    q = tok.soft_targets(x, 1.5)
    assert q.shape == (40, 12, 32) and torch.allclose(q.sum(-1), torch.ones(40, 12))
    assert (q.argmax(-1) - tok.encode(x)).abs().max() <= 1  # the peak is the hard label or its neighbour
    u = ((x - tok.low) / tok.bin_width - 0.5).reshape(40, -1)
    mean = (q * torch.arange(32.0)).sum(-1)
    inner = (u > 6) & (u < 25)  # away from the ends, where the Gaussian is cut off
    assert inner.any() and torch.allclose(mean[inner], u[inner], atol=1e-3)  # a label between bins stays between them


def test_quantile_soft_targets_are_centred_between_the_bin_means():
    data = smooth_chunks(40, 6, 2, seed=4)
    tok = make_tokenizer("quantile", 16, 2, 6).fit(data)
    assert tok.ordinal
    c = tok.centres  # (D_a, V) sorted bin means
    mid = 0.75 * c[:, 5] + 0.25 * c[:, 6]  # a quarter of the way from bin 5's mean to bin 6's
    x = torch.stack([c[:, 5], mid, c[:, 9]]).reshape(1, 3, 2).repeat(1, 2, 1)  # (1, T_p=6, D_a=2)
    q = tok.soft_targets(x, 1.0)
    assert q.shape == (1, 12, 16) and torch.allclose(q.sum(-1), torch.ones(1, 12))
    mean = (q * torch.arange(16.0)).sum(-1).reshape(6, 2)
    assert torch.allclose(mean[:3], torch.tensor([[5.0, 5.0], [5.25, 5.25], [9.0, 9.0]]), atol=1e-3)
    assert (q.argmax(-1) == tok.encode(x)).all()  # at and near a bin mean the peak is the hard label


def tok_means(tok, x: torch.Tensor, logits: torch.Tensor, w: int) -> torch.Tensor:
    """(B, K) the posterior mean of each token's value over the bins within w of x, by hand."""
    values, p = tok._token_values(), logits.softmax(-1)
    out = torch.empty(x.shape)
    for b in range(x.shape[0]):
        for i in range(x.shape[1]):
            lo, hi = max(0, int(x[b, i]) - w), min(tok.vocab_size, int(x[b, i]) + w + 1)
            out[b, i] = (p[b, i, lo:hi] * values[i, lo:hi]).sum() / p[b, i, lo:hi].sum()
    return out


@pytest.mark.parametrize("name", ["bin", "quantile", "dct"])
def test_decode_local_is_the_posterior_mean_within_the_window_of_the_draw(name):
    data = smooth_chunks(64, 6, 2, seed=5)
    v = 16
    tok = make_tokenizer(name, v, 2, 6).fit(data)
    k = tok.num_tokens
    values = tok._token_values()  # (K, V)
    x = tok.encode(torch.from_numpy(data[:3]))  # (3, K)
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, k, v, generator=g) * 2
    logits[..., 0] += 6  # a far mode every window away from it must leave out
    for w in (1, 3):
        assert torch.allclose(tok.decode_local(x, logits, w), tok._decode_values(tok_means(tok, x, logits, w)), atol=1e-5)
    assert not torch.allclose(tok.decode_local(x, logits, 3), tok.decode(x), atol=1e-3)
    assert torch.equal(tok.decode_local(x, logits, 0), tok.decode(x))  # window 0 is the plain decode
    peaked = torch.full((3, k, v), -30.0).scatter(-1, x[..., None], 0.0)  # all mass on the drawn bin
    assert torch.allclose(tok.decode_local(x, peaked, 3), tok.decode(x), atol=1e-5)
    unknown = logits.clone()
    unknown[:, :4] = float("nan")  # never drawn (a clamped prefix token): its own bin
    values_of = tok._decode_values  # the first 4 tokens keep their own bin's value, the others their local mean
    mixed = torch.cat([values.gather(1, x.T).T[:, :4], tok_means(tok, x, logits, 3)[:, 4:]], dim=1)
    assert torch.allclose(tok.decode_local(x, unknown, 3), values_of(mixed), atol=1e-5)
    with pytest.raises(TokenizerError, match="window must be >= 0"):
        tok.decode_local(x, logits, -1)
    with pytest.raises(TokenizerError, match=r"logits of shape \(B, K, V\)"):
        tok.decode_local(x, logits[..., :-1], 2)


def test_mode_bins_split_a_row_at_deep_dips_only():
    """A mode runs between the lowest bins of the deep dips between peaks; far-tail wiggles and shallow notches are
    not modes, and every bin belongs to the mode of the peak on its side of the split."""
    def row(vals):
        p = torch.tensor(vals, dtype=torch.float32)
        return p / p.sum()

    two = row([1, 2, 5, 2, 1, 0.5, 1, 6, 3, 1])  # two peaks (bins 2 and 7), the dip at bin 5
    notch = row([1, 2, 5, 4.9, 5, 2, 1, 0.5, 0.4, 0.3])  # one mode with a notch
    tail = row([0.01, 0.02, 0.01, 1, 3, 1, 0.02, 0.03, 0.02, 0.01])  # one mode, wiggles far out
    p = torch.stack([two, notch, tail])
    for x in range(10):
        got = mode_bins(p, torch.full((3,), x))
        assert got[0].tolist() == [x < 5] * 5 + [x >= 5] * 5
        assert got[1:].all()
    batch = p.expand(2, 4, 3, 10)  # any leading shape
    assert mode_bins(batch, torch.full((2, 4, 3), 8)).shape == (2, 4, 3, 10)


@pytest.mark.parametrize("name", ["bin", "quantile", "dct"])
def test_decode_mode_is_the_mean_of_the_drawn_mode(name):
    """A unimodal posterior decodes to its mean whichever bin was drawn; a bimodal one to the mean of the drawn
    bin's mode, never to a value between the modes; a never-drawn (NaN) row to its own bin."""
    v = 16
    tok = make_tokenizer(name, v, 2, 6).fit(smooth_chunks(64, 6, 2, seed=5))
    k = tok.num_tokens
    j = torch.arange(v, dtype=torch.float32)
    one = -0.5 * ((j - 7) / 2) ** 2  # one Gaussian mode at bin 7
    two = torch.logaddexp(-0.5 * ((j - 3) / 1) ** 2, -0.5 * ((j - 12) / 1) ** 2)  # modes at bins 3 and 12
    for x in (2, 7, 12):
        tokens = torch.full((1, k), x)
        full = tok.decode_local(tokens, one.expand(1, k, v), v)  # a window of the whole row: the posterior mean
        assert torch.allclose(tok.decode_mode(tokens, one.expand(1, k, v)), full, atol=1e-5)
    near3, near12 = torch.full((1, k), 2), torch.full((1, k), 13)
    left = two.masked_fill(j >= 7, -1e9).expand(1, k, v)  # bins 7 and 8 tie for the dip: the first splits
    right = two.masked_fill(j < 7, -1e9).expand(1, k, v)
    assert torch.allclose(tok.decode_mode(near3, two.expand(1, k, v)), tok.decode_local(near3, left, v), atol=1e-5)
    assert torch.allclose(tok.decode_mode(near12, two.expand(1, k, v)), tok.decode_local(near12, right, v), atol=1e-5)
    between = tok.decode_local(near3, two.expand(1, k, v), v)  # the whole row's mean lies between the modes
    assert not torch.allclose(tok.decode_mode(near3, two.expand(1, k, v)), between, atol=1e-2)
    unknown = torch.full((1, k, v), float("nan"))
    assert torch.allclose(tok.decode_mode(near3, unknown), tok.decode(near3), atol=1e-5)
    with pytest.raises(TokenizerError, match=r"logits of shape \(B, K, V\)"):
        tok.decode_mode(near3, two.expand(1, k, v)[..., :-1])


def test_decode_local_is_refused_by_tokenizers_without_ordinal_bins():
    tok = make_tokenizer("kdtree", 8, 2, 6).fit(smooth_chunks(64, 6, 2))
    x = torch.zeros(1, tok.num_tokens, dtype=torch.long)
    with pytest.raises(TokenizerError, match="no ordinal bins"):
        tok.decode_local(x, torch.zeros(1, tok.num_tokens, 8), 2)
    with pytest.raises(TokenizerError, match="no ordinal bins"):
        tok.decode_mode(x, torch.zeros(1, tok.num_tokens, 8))


@pytest.mark.parametrize("name", ["kdtree", "perdimvq"])
def test_soft_targets_are_refused_by_tokenizers_without_uniform_ordinal_bins(name):
    data = smooth_chunks(64, 6, 2)
    tok = make_tokenizer(name, 8, 2, 6).fit(data)
    assert not tok.ordinal
    with pytest.raises(TokenizerError, match="no ordinal bins"):
        tok.soft_targets(torch.from_numpy(data), 1.0)


@settings(max_examples=10, deadline=None, derandomize=True)
@given(vocab=st.integers(2, 200), n=st.integers(20, 120), seed=st.integers(0, 10_000))
def test_quantile_bins_hold_balanced_counts(vocab, n, seed):
    horizon, dim = 4, 2
    values = n * horizon
    if values < vocab:
        return
    rng = np.random.default_rng(seed)
    data = rng.standard_normal((n, horizon, dim)).astype(np.float32)  # distinct values
    tok = make_tokenizer("quantile", vocab, dim, horizon).fit(data)
    tokens = tok.encode(torch.from_numpy(data)).reshape(-1, dim)
    for d in range(dim):
        counts = torch.bincount(tokens[:, d], minlength=vocab)
        assert counts.min() >= values // vocab and counts.max() <= -(-values // vocab), counts


@settings(max_examples=10, deadline=None, derandomize=True)
@given(depth=st.integers(1, 8), n=st.integers(64, 200), dim=st.integers(1, 5), seed=st.integers(0, 10_000))
def test_kdtree_has_exactly_v_balanced_leaves(depth, n, dim, seed):
    vocab, horizon = 2**depth, 2
    rng = np.random.default_rng(seed)
    data = (rng.standard_normal((n, horizon, dim)) * rng.uniform(0.1, 2.0, dim)).astype(np.float32)
    if n * horizon < vocab:
        return
    tok = make_tokenizer("kdtree", vocab, dim, horizon).fit(data)
    counts = torch.bincount(tok.encode(torch.from_numpy(data)).reshape(-1), minlength=vocab)
    assert counts.shape == (vocab,)
    assert counts.min() >= 1 and counts.max() - counts.min() <= 1, counts


def test_kdtree_refuses_a_vocabulary_that_is_not_a_power_of_two():
    with pytest.raises(TokenizerError, match="power of two"):
        make_tokenizer("kdtree", 48, 2, 4)


@pytest.mark.parametrize("name", ["bin", "quantile", "kdtree"])
def test_encode_of_decode_is_the_identity_on_tokens(name):
    vocab, horizon, dim = 64, 8, 3
    tok = make_tokenizer(name, vocab, dim, horizon).fit(smooth_chunks(300, horizon, dim))
    g = torch.Generator().manual_seed(1)
    tokens = torch.randint(vocab, (50, tok.num_tokens), generator=g)
    assert torch.equal(tok.encode(tok.decode(tokens)), tokens)


@pytest.mark.parametrize("name", VQ)
def test_vq_reconstruction_error_falls_as_it_trains(name):
    horizon, dim, vocab = 8, 2, 16
    data = smooth_chunks(400, horizon, dim)
    x = torch.from_numpy(data)

    def mse(steps: int) -> float:
        tok = make_tokenizer(name, vocab, dim, horizon, steps=steps, batch_size=128).fit(data)
        return float(((tok.decode(tok.encode(x)) - x) ** 2).mean())

    short, trained = mse(5), mse(150)
    assert trained < 0.7 * short, (short, trained)
    tok = make_tokenizer(name, vocab, dim, horizon, steps=150, batch_size=128).fit(data)
    hist = tok.loss_history
    assert len(hist) == 150 and np.mean(hist[-15:]) < 0.7 * np.mean(hist[:15])


@pytest.mark.parametrize("name", VQ)
def test_vq_fit_is_seeded_and_leaves_weights_frozen(name):
    data = smooth_chunks(64, 4, 2)
    a = make_tokenizer(name, 8, 2, 4, seed=3, **FAST_VQ).fit(data)
    b = make_tokenizer(name, 8, 2, 4, seed=3, **FAST_VQ).fit(data)
    x = torch.from_numpy(data)
    assert torch.equal(a.encode(x), b.encode(x))
    assert all(not p.requires_grad for p in a.parameters())


@pytest.mark.parametrize("name", ALL)
def test_state_round_trips_through_safetensors(name, tmp_path):
    horizon, dim = 4, 2
    data = smooth_chunks(64, horizon, dim)
    tok = make_tokenizer(name, 8, dim, horizon, **(FAST_VQ if name in VQ else {})).fit(data)
    path = tmp_path / "tok.safetensors"
    save_file({k: v.contiguous() for k, v in tok.state_dict().items()}, str(path))
    fresh = tokenizer_from_config(tok.config())
    assert not fresh.is_fitted
    fresh.load_state_dict(load_file(str(path)))
    x = torch.from_numpy(data)
    assert fresh.is_fitted
    assert torch.equal(fresh.encode(x), tok.encode(x))
    assert torch.allclose(fresh.decode(tok.encode(x)), tok.decode(tok.encode(x)))


@pytest.mark.parametrize("name", ALL)
def test_bad_input_gets_a_clear_error(name):
    horizon, dim = 4, 2
    tok = make_tokenizer(name, 8, dim, horizon, **(FAST_VQ if name in VQ else {}))
    data = smooth_chunks(32, horizon, dim)
    with pytest.raises(TokenizerError, match="before encode"):
        tok.encode(torch.from_numpy(data))
    bad = data.copy()
    bad[3, 1, 0] = np.nan
    with pytest.raises(TokenizerError, match="NaN"):
        tok.fit(bad)
    with pytest.raises(TokenizerError, match=r"\(B, 4, 2\)"):
        tok.fit(data[:, :, :1])
    with pytest.raises(TokenizerError, match=r"\(B, 4, 2\)"):
        tok.fit(data[0])
    tok.fit(data)
    with pytest.raises(TokenizerError, match=r"in \[0, 8\)"):
        tok.decode(torch.full((1, tok.num_tokens), 8))
    with pytest.raises(TokenizerError, match="shape"):
        tok.decode(torch.zeros(1, tok.num_tokens + 1, dtype=torch.long))


@pytest.mark.parametrize(
    ("name", "chunks"), [("quantile", 3), ("kdtree", 3), ("vqvae", 3), ("perdimvq", 3), ("chunkvq", 40), ("chunkperdimvq", 40)]
)
def test_vocabulary_larger_than_the_data_supports_is_refused(name, chunks):
    tok = make_tokenizer(name, 64, 2, 4, **(FAST_VQ if name in VQ else {}))
    with pytest.raises(TokenizerError, match="vocab_size=64 needs at least 64"):
        tok.fit(smooth_chunks(chunks, 4, 2))


def test_constructor_validates_sizes():
    for kwargs in ({"vocab_size": 1}, {"action_dim": 0}, {"horizon": -2}, {"vocab_size": 2.5}):
        args = {"vocab_size": 16, "action_dim": 2, "horizon": 4, **kwargs}
        with pytest.raises(TokenizerError, match="must be an integer"):
            TOKENIZERS["bin"](**args)
    with pytest.raises(TokenizerError, match="lr must be"):
        make_tokenizer("vqvae", 16, 2, 4, lr=-1.0)


@pytest.mark.parametrize("name", ["bin", "vqvae"])
def test_a_dtype_cast_leaves_the_state_in_float32(name):
    data = smooth_chunks(64, 4, 2)
    tok = make_tokenizer(name, 8, 2, 4, **(FAST_VQ if name in VQ else {})).fit(data)
    x = torch.from_numpy(data)
    before = tok.decode(tok.encode(x))
    tok.to(torch.bfloat16)
    assert all(t.dtype in (torch.float32, torch.bool, torch.long) for t in [*tok.parameters(), *tok.buffers()])
    assert torch.equal(tok.decode(tok.encode(x)), before)


def test_dct_round_trip_error_is_the_sum_of_its_coefficients_quantization_errors():
    """The DCT is orthonormal: the squared error in time equals the squared error of the coefficients, each at
    most half a bin."""
    from dfmp.train.tokenizers.dct import dct_matrix

    m = dct_matrix(16)
    assert torch.allclose(m @ m.T, torch.eye(16), atol=1e-5)
    data = torch.from_numpy(smooth_chunks(400, 16, 3))
    tok = make_tokenizer("dct", 64, 3, 16).fit(data)
    back = tok.decode(tok.encode(data))
    c_err = tok.coefficients(back) - tok.coefficients(data)
    assert torch.allclose(((back - data) ** 2).sum((1, 2)), (c_err**2).sum((1, 2)), rtol=1e-3, atol=1e-7)
    assert bool((c_err.abs() <= tok.bin_width / 2 + 1e-5).all())
    assert torch.equal(tok.encode(back), tok.encode(data))  # decode lands inside each coefficient's bin
    assert torch.equal(tok.token_positions(), torch.arange(48) // 3)  # frequency-major, D_a per frequency


def test_dct_token_noise_is_smooth_in_time_where_bin_token_noise_is_not():
    """One token off by one bin everywhere (the independent per-token noise of a factorized draw): the chunk's
    jerk (third difference) stays far smaller with dct than with per-step bins, at the same round-trip error."""
    rng = np.random.default_rng(3)  # smooth motions like demonstrations (no white noise: it fills every frequency)
    t = np.linspace(0.0, 1.0, 16)[None, :, None]
    data = torch.from_numpy((0.8 * np.sin(2 * np.pi * rng.uniform(0.2, 1.0, (2000, 1, 2)) * t
                                          + rng.uniform(0, 2 * np.pi, (2000, 1, 2)))).astype(np.float32))
    gen = torch.Generator().manual_seed(0)
    jerk = {}
    for name in ("bin", "dct"):
        tok = make_tokenizer(name, 64, 2, 16).fit(data)
        x = tok.encode(data[:200])
        noisy = (x + torch.randint(-1, 2, x.shape, generator=gen)).clamp(0, 63)
        a = tok.decode(noisy)
        jerk[name] = float((a[:, 3:] - 3 * a[:, 2:-1] + 3 * a[:, 1:-2] - a[:, :-3]).abs().mean())
    assert jerk["dct"] < 0.25 * jerk["bin"], jerk


def test_dct_prefix_guidance_is_the_change_in_the_prefix_log_likelihood():
    """g(f, d, v) = log N(a_known | chunk with coefficient (f, d) at token v, sigma) - the same at mu, checked by
    brute force: decoding with that one coefficient replaced, every other at its current value or posterior mean."""
    torch.manual_seed(0)
    horizon, dim, vocab, sigma = 8, 2, 16, 0.1
    data = torch.from_numpy(smooth_chunks(300, horizon, dim))
    tok = make_tokenizer("dct", vocab, dim, horizon).fit(data)
    x = tok.encode(data[:2])
    x[:, ::3] = vocab  # some tokens still masked
    logits = torch.randn(2, horizon * dim, vocab)
    known = torch.zeros(2, horizon, dtype=torch.bool)
    known[:, :3] = True
    target = data[2:4]
    g = tok.prefix_guidance(x, logits, target, known, sigma)
    centres = tok.centres()
    p = logits.softmax(-1).reshape(2, horizon, dim, vocab)
    xs = x.reshape(2, horizon, dim)
    mu = torch.where(xs >= vocab, (p * centres).sum(-1), centres.expand(2, -1, -1, -1).gather(-1, xs.clamp(max=vocab - 1)[..., None])[..., 0])

    def loglik(c):
        a = torch.einsum("ft,bfd->btd", tok.basis, c)
        return -(((target - a) ** 2) * known[..., None]).sum((1, 2)) / (2 * sigma**2)

    base = loglik(mu)
    for f, d, v in [(0, 0, 3), (2, 1, 15), (7, 0, 0), (3, 1, 8)]:
        c = mu.clone()
        c[:, f, d] = centres[f, d, v]
        assert torch.allclose(g[:, f * dim + d, v], loglik(c) - base, rtol=1e-3, atol=1e-3)


def test_dfmp_train_help_names_every_registered_tokenizer():
    """``dfmp train --help`` lists the tokenizers without importing torch: the list must be the registry's."""
    from dfmp.train.train_cli import TOKENIZER_NAMES

    assert sorted(TOKENIZER_NAMES) == sorted(TOKENIZERS)
