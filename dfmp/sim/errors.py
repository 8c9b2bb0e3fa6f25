"""Exception base of the `sim` package."""

from __future__ import annotations

from dfmp.errors import DfmpError


class SimError(DfmpError):
    """Base of every error the `sim` package raises on purpose (unknown task/camera, bad targets)."""


class UnknownTaskError(SimError):
    """A task name is not registered; the message lists the registered names."""
