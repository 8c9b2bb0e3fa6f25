"""DFMP's config defaults, a plain dict without torch (the demo's settings and the paper bench read them).

May import nothing of dfmp; :mod:`dfmp.train.policies.dfmp.policy` documents every key.
"""

from __future__ import annotations

DEFAULTS: dict = {
    "tokenizer": "bin",
    "vocab_size": 256,
    "tokenizer_options": {},
    "embed_dim": 128,
    "token_layout": "auto",
    "loss": "kl",
    "source": "mask",
    "flow_steps": 10,
    "jump": "euler",
    "eps": 1e-3,
    "temperature": 1.0,
    "last_argmax": False,
    "samples": 1,
    "consensus": 0,
    "label_sigma": 0.0,
    "loss_on": "all",
    "unmask": "auto",
    "prefix_train": 0.0,
    "prefix_sigma": 0.05,
    "choice_anneal": True,
    "unmask_grid": "uniform",
    "decode_window": "auto",
    "min_p": 0.1,
    "decode_smooth": 1.5,
    "choice_temperature": 1.0,
    "held_dims": [],
}

SAMPLING_KEYS: frozenset[str] = frozenset({
    "flow_steps", "jump", "temperature", "last_argmax", "samples", "consensus", "unmask", "prefix_sigma",
    "choice_anneal", "decode_window", "unmask_grid", "min_p", "decode_smooth", "choice_temperature",
})
"""The keys of :data:`DEFAULTS` that change inference only (``dfmp eval|deploy --set``, ``InferencePolicy.set_sampling``)."""

