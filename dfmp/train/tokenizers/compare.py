"""Reconstruction error of every tokenizer at every vocabulary size (the paper's Figure 6).

``action_chunks`` cuts a replay buffer's ``data/action`` into the training windows of T_p steps
(edge-padded inside episodes, the sampler the trainer uses) and normalizes them to [-1, 1] with
a min/max normalizer fitted on the actions; ``compare_tokenizers`` fits each tokenizer on them and
reports MSE(decode(encode(a)), a) in normalized action units. A combination the data cannot
support (a vocabulary above the number of units, a KD-tree vocabulary that is not a power of
two) is reported as ``None`` with its reason.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dfmp.train.errors import TokenizerError, TrainError
from dfmp.train.tokenizers.base import available_tokenizers, make_tokenizer


def action_chunks(
    dataset: str | Path, horizon: int = 16, max_chunks: int | None = 20_000, seed: int = 0
) -> np.ndarray:
    """Normalized action chunks (N, T_p, D_a) of a zarr replay store, at most ``max_chunks`` (seeded subset)."""
    from dfmp.train.data.normalizer import MinMaxNormalizer
    from dfmp.train.data.replay import load_replay
    from dfmp.train.data.sampler import SequenceSampler

    buffer = load_replay(dataset, keys=("action",))
    action = buffer.require("action").astype(np.float32)
    if action.ndim != 2:
        raise TrainError(f"data/action must be (N, D_a), got shape {action.shape}")
    sampler = SequenceSampler(buffer.episode_ends, np.arange(buffer.n_episodes), T_o=1, T_p=horizon, T_a=1)
    if len(sampler) == 0:
        raise TrainError(f"{dataset}: no episode is long enough for chunks of {horizon} steps")
    idx = np.arange(len(sampler))
    if max_chunks is not None and len(idx) > max_chunks:
        idx = np.sort(np.random.default_rng(seed).choice(len(idx), max_chunks, replace=False))
    normalizer = MinMaxNormalizer.fit(action)
    return np.asarray(normalizer.normalize(action[sampler.windows(idx)]), dtype=np.float32)


@dataclass
class Comparison:
    """``mse[name][str(V)]`` (None where unsupported) and ``skipped[name][str(V)]`` = the reason."""

    mse: dict[str, dict[str, float | None]] = field(default_factory=dict)
    skipped: dict[str, dict[str, str]] = field(default_factory=dict)


def fit_options(names: Sequence[str], vq_steps: int = 400, seed: int = 0) -> dict[str, dict]:
    """Constructor options for ``compare_tokenizers``: ``seed`` for all, ``steps`` for the VQ tokenizers."""
    from dfmp.train.tokenizers.base import TOKENIZERS
    from dfmp.train.tokenizers.vq import VQTokenizer

    return {n: {"seed": seed, **({"steps": vq_steps} if issubclass(TOKENIZERS[n], VQTokenizer) else {})}
            for n in names if n in TOKENIZERS}


def reconstruction_mse(name: str, vocab: int, chunks: np.ndarray, batch: int = 4096, **options) -> float:
    """Fit tokenizer ``name`` with vocabulary ``vocab`` on chunks (N, T_p, D_a); MSE of the round trip."""
    tok = make_tokenizer(name, vocab, chunks.shape[2], chunks.shape[1], **options).fit(chunks)
    x = torch.from_numpy(chunks)
    total = 0.0
    for start in range(0, len(x), batch):
        part = x[start : start + batch]
        total += float(((tok.decode(tok.encode(part)) - part) ** 2).sum())
    return total / x.numel()


def compare_tokenizers(
    chunks: np.ndarray,
    vocab_sizes: Sequence[int],
    names: Sequence[str] | None = None,
    options: dict[str, dict] | None = None,
    on_done: Callable[[str, int], None] | None = None,
) -> Comparison:
    """MSE of every tokenizer in ``names`` (default: all) at every vocabulary size.

    Args:
        chunks: normalized action chunks (N, T_p, D_a).
        vocab_sizes: V values, e.g. (16, 64, 256, 1024).
        options: per-tokenizer constructor options, e.g. ``{"vqvae": {"steps": 200}}``.
        on_done: called after each (name, V), for progress reporting.
    """
    names = list(names) if names is not None else available_tokenizers()
    unknown = sorted(set(names) - set(available_tokenizers()))
    if unknown:
        raise TokenizerError(f"unknown tokenizers {unknown}; available: {', '.join(available_tokenizers())}")
    result = Comparison()
    for name in names:
        result.mse[name], result.skipped[name] = {}, {}
        for vocab in vocab_sizes:
            try:
                result.mse[name][str(vocab)] = reconstruction_mse(name, int(vocab), chunks, **(options or {}).get(name, {}))
            except TokenizerError as exc:
                result.mse[name][str(vocab)] = None
                result.skipped[name][str(vocab)] = str(exc)
            if on_done is not None:
                on_done(name, int(vocab))
    return result


def plot_comparison(mse: dict[str, dict[str, float | None]], path: str | Path, title: str = "") -> Path:
    """Write a PNG with one line per tokenizer: MSE (log) against vocabulary size (log2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for name, by_vocab in mse.items():
        points = sorted((int(v), e) for v, e in by_vocab.items() if e is not None)
        if points:
            ax.plot([v for v, _ in points], [max(e, 1e-12) for _, e in points], marker="o", label=name)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("vocabulary size V")
    ax.set_ylabel("reconstruction MSE (normalized units)")
    ax.set_title(title or "tokenizer reconstruction error")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
