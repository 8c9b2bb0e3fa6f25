"""Intel RealSense colour stream (optional: ``pip install 'dfmp[realsense]'``)."""

from __future__ import annotations

import numpy as np

from dfmp.clock import Clock
from dfmp.robots.cameras.base import Camera, Encoder
from dfmp.robots.errors import CameraError


class RealSenseCamera(Camera):
    """Args: serial (None = first device), width/height [px], fps [Hz]."""

    def __init__(
        self,
        serial: str | None = None,
        name: str = "realsense",
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        clock: Clock | None = None,
        encoder: Encoder | None = None,
    ) -> None:
        super().__init__(name, clock, encoder)
        self.serial, self.width, self.height, self.fps = serial, width, height, fps
        self._pipe = None

    def open(self) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise CameraError("RealSense cameras need pyrealsense2: pip install 'dfmp[realsense]'") from None
        cfg = rs.config()
        if self.serial:
            cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        pipe = rs.pipeline()
        try:
            pipe.start(cfg)
        except RuntimeError as e:
            raise CameraError(f"camera {self.name!r}: cannot start RealSense {self.serial or '(any)'}: {e}") from None
        self._pipe = pipe

    def close(self) -> None:
        if self._pipe is not None:
            self._pipe.stop()
            self._pipe = None

    def capture(self) -> np.ndarray | None:
        if self._pipe is None:
            self.open()
        frames = self._pipe.poll_for_frames()
        color = frames.get_color_frame() if frames else None
        if not color:
            return None
        return np.asanyarray(color.get_data()).copy()
