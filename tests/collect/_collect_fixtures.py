"""Synthetic messages for collect tests (not a test module)."""

from __future__ import annotations

import numpy as np

from dfmp.messages import CameraFrame, EndEffectorPose, JointCommand, JointState

NAMES = tuple(f"j{i}" for i in range(6))


def jpeg(h: int = 48, w: int = 64, value: int = 0) -> bytes:
    import cv2

    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = value % 256
    img[: h // 2, : w // 2, 1] = 200
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def state(t_ns: int, q: np.ndarray, g: float = 0.0) -> JointState:
    return JointState(t_ns, NAMES, q, np.zeros(6), np.zeros(6), np.array([g]))


def command(t_ns: int, q: np.ndarray, g: float = 0.0, source: str = "teleop") -> JointCommand:
    return JointCommand(t_ns, q, np.array([g]), source)


def ee(t_ns: int, x: float) -> EndEffectorPose:
    return EndEffectorPose(t_ns, ("tool0",), np.array([[x, 0.1, 0.2, 1.0, 0.0, 0.0, 0.0]]))


def frame(t_ns: int, seq: int, cam: str = "front", data: bytes | None = None) -> CameraFrame:
    return CameraFrame(t_ns, cam, 64, 48, "jpeg", data if data is not None else jpeg(value=seq), seq)
