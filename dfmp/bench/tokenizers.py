"""Tokenizer benchmarks: fit time, and encode / decode time per chunk at batch 1 and batch 256,
for all eight tokenizers at V = 256, T_p = 16, D_a = 7 (CPU, one torch thread)."""

from __future__ import annotations

import time

import numpy as np

from dfmp.bench._util import pct, quick, row

VOCAB, HORIZON, DIM = 256, 16, 7


def _chunks(n: int, seed: int = 0) -> np.ndarray:
    """Smooth random action chunks (n, T_p, D_a) in [-1, 1]."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, HORIZON)[None, :, None]
    x = 0.8 * np.sin(2 * np.pi * rng.uniform(0.3, 1, (n, 1, DIM)) * t + rng.uniform(0, 6.3, (n, 1, DIM)))
    return np.clip(x + 0.03 * rng.standard_normal(x.shape), -1, 1).astype(np.float32)


def _time(fn, repeats: int) -> list[float]:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _encode_decode_rows(name: str, tok, one, many, repeats: int) -> list[dict]:
    """Median encode/decode times of ``tok`` at B = 1 and per chunk at B = len(many); round-trip MSE."""
    tokens_one, tokens_many = tok.encode(one), tok.encode(many)
    per_chunk = 1e6 / len(many)
    timed = [
        ("encode B=1 (median)", lambda: tok.encode(one), repeats, 1e6),
        ("decode B=1 (median)", lambda: tok.decode(tokens_one), repeats, 1e6),
        (f"encode B={len(many)} per chunk", lambda: tok.encode(many), repeats // 4, per_chunk),
        (f"decode B={len(many)} per chunk", lambda: tok.decode(tokens_many), repeats // 4, per_chunk),
    ]
    rows = [row("tokenizers", f"{name} {what}", pct(_time(fn, n), 50, scale), "us") for what, fn, n, scale in timed]
    mse = float(((tok.decode(tokens_many) - many) ** 2).mean())
    rows.append(row("tokenizers", f"{name} reconstruction MSE (K={tok.num_tokens})", mse, "norm^2"))
    return rows


def run() -> list[dict]:
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: one thread is fastest, and the figures do not depend on load from others
    try:
        return _run()
    finally:
        torch.set_num_threads(threads)


def _run() -> list[dict]:
    import torch

    from dfmp.train.tokenizers import available_tokenizers, make_tokenizer
    from dfmp.train.tokenizers.vq import VQTokenizer

    repeats = 20 if quick() else 200
    data = _chunks(1000 if quick() else 4000)
    one = torch.from_numpy(data[:1])
    many = torch.from_numpy(data[:256])
    rows = []
    for name in available_tokenizers():
        probe = make_tokenizer(name, VOCAB, DIM, HORIZON)
        options = {"steps": 100 if quick() else 400} if isinstance(probe, VQTokenizer) else {}
        tok = make_tokenizer(name, VOCAB, DIM, HORIZON, **options)
        t0 = time.perf_counter()
        tok.fit(data)
        rows.append(row("tokenizers", f"{name} fit ({len(data)} chunks, {options or 'closed form'})",
                        time.perf_counter() - t0, "s"))
        rows += _encode_decode_rows(name, tok, one, many, repeats)
    return rows
