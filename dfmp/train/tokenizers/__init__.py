"""Action tokenizers: continuous action chunks (B, T_p, D_a) <-> discrete tokens (B, K) in [0, V).

Seven, one module each: ``bin``, ``quantile``, ``kdtree``, ``vqvae``, ``perdimvq``, ``chunkvq``,
``chunkperdimvq``. Build one with :func:`make_tokenizer`; the registry fills itself lazily.
"""

from dfmp.train.tokenizers.base import (
    TOKENIZERS,
    Tokenizer,
    available_tokenizers,
    make_tokenizer,
    register_tokenizer,
    tokenizer_from_config,
)

__all__ = [
    "TOKENIZERS",
    "Tokenizer",
    "available_tokenizers",
    "make_tokenizer",
    "register_tokenizer",
    "tokenizer_from_config",
]
