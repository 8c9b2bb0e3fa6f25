"""OpenCV capture: a V4L2 device index (``0`` = /dev/video0) or a video file, resized optionally."""

from __future__ import annotations

import numpy as np

from dfmp.clock import Clock
from dfmp.robots.cameras.base import Camera, Encoder
from dfmp.robots.errors import CameraError


class OpenCVCamera(Camera):
    """Args:
    source: device index or path (device node or video file).
    name: camera name.
    width, height: requested capture size [px] (devices); frames are resized to it if they differ.
    fps: requested device rate [Hz].
    loop: restart a video file at its end instead of returning None.
    """

    def __init__(
        self,
        source: int | str,
        name: str = "cam0",
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        loop: bool = False,
        clock: Clock | None = None,
        encoder: Encoder | None = None,
    ) -> None:
        super().__init__(name, clock, encoder)
        self.source = source
        self.size = (width, height) if width and height else None
        self.fps = fps
        self.loop = loop
        self._cap = None

    def open(self) -> None:
        import cv2

        src = int(self.source) if isinstance(self.source, str) and self.source.isdigit() else self.source
        cap = cv2.VideoCapture(src, cv2.CAP_V4L2) if isinstance(src, int) else cv2.VideoCapture(str(src))
        if not cap.isOpened():
            raise CameraError(f"camera {self.name!r}: cannot open {self.source!r}")
        if isinstance(src, int):
            if self.size:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size[0])
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size[1])
            if self.fps:
                cap.set(cv2.CAP_PROP_FPS, self.fps)
        self._cap = cap

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def capture(self) -> np.ndarray | None:
        import cv2

        if self._cap is None:
            self.open()
        ok, bgr = self._cap.read()
        if not ok and self.loop:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, bgr = self._cap.read()
        if not ok or bgr is None:
            return None
        if self.size and (bgr.shape[1], bgr.shape[0]) != self.size:
            bgr = cv2.resize(bgr, self.size, interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
