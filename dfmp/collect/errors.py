"""Exception base of the ``collect`` package."""

from __future__ import annotations

from dfmp.errors import DfmpError
from dfmp.robots.errors import CameraError

__all__ = ["AlignmentError", "CameraError", "CollectError", "ExportError", "LeaderError", "RecorderError"]


class CollectError(DfmpError):
    """Base of every error the collect package raises on purpose."""


class LeaderError(CollectError):
    """A leader could not be configured, connected or read (names the port/servo and the reason)."""


class AlignmentError(CollectError):
    """Leader and follower are too far apart to start following (names the joints and gaps)."""


class RecorderError(CollectError):
    """An episode file could not be written, read or recovered."""


class ExportError(CollectError):
    """Episodes could not be exported to, or read from, a dataset."""
