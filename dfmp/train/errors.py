"""Exceptions of the ``train`` package: every error it raises on purpose derives from :class:`TrainError`."""

from __future__ import annotations

from dfmp.errors import DfmpError


class TrainError(DfmpError):
    """Base of every deliberate error in ``train`` (bad dataset, bad config, refused checkpoint)."""


class TokenizerError(TrainError):
    """A tokenizer got input it cannot handle (NaN, wrong shape, vocabulary the data cannot support)."""
