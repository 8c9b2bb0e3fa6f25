"""Exception base of the `deploy` package: every error it raises on purpose derives from DeployError."""

from __future__ import annotations

from dfmp.errors import DfmpError


class DeployError(DfmpError):
    """Base of every error the `deploy` package raises on purpose (bad config, bad chunk, refused checkpoint)."""


class IncompatibleCheckpointError(DeployError):
    """A checkpoint's robot, action space or dimensions do not fit the robot it is deployed on."""
