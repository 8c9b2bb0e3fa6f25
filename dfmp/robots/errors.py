"""Exception base of the `robots` package: every error it raises on purpose derives from RobotError."""

from __future__ import annotations

from dfmp.errors import DfmpError


class RobotError(DfmpError):
    """Base of every error the `robots` package raises on purpose (bad spec name, bad input, IK failure)."""


class UnknownRobotError(RobotError):
    """A robot name is not registered; the message lists the registered names."""


class KinematicsError(RobotError):
    """Kinematics input has the wrong shape or holds NaN/Inf, or a frame does not exist."""


class IKError(RobotError):
    """An IK request cannot be served: NaN/Inf in the target or the current configuration, or bad shape."""


class CameraError(RobotError):
    """A camera could not be opened or read (names the camera and the reason)."""
