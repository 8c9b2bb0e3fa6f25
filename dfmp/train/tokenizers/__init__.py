"""Action tokenizers: continuous action chunks (B, T_p, D_a) <-> discrete tokens (B, K) in [0, V).

Eight, one module each: ``bin``, ``quantile``, ``dct`` (bins over the chunk's DCT coefficients),
``kdtree``, ``vqvae``, ``perdimvq``, ``chunkvq``, ``chunkperdimvq``. Build one with :func:`make_tokenizer`; the registry fills itself lazily.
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
