"""The camera interface, JPEG encoding, and capture counters (fps, dropped frames).

A camera is a component: ``grab()`` captures one image now and returns a
:class:`dfmp.messages.CameraFrame` (JPEG by default) stamped at capture, or None when the source
had nothing (counted as dropped). A node calls it at the camera's rate and publishes the frames.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass

import numpy as np

from dfmp.clock import NS_PER_S, Clock, WallClock
from dfmp.messages import CameraFrame
from dfmp.robots.errors import CameraError


@dataclass(frozen=True)
class CameraStats:
    """Attributes: frames delivered, dropped (failed grabs + seq gaps), fps over the last ~2 s [Hz]."""

    frames: int
    dropped: int
    fps: float


def _check_rgb(rgb: np.ndarray) -> None:
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise CameraError(f"expected an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")


class JpegEncoder:
    """RGB (H, W, 3) uint8 -> JPEG bytes with OpenCV at ``quality`` (1..100); ``encoding`` = ``jpeg``."""

    encoding = "jpeg"

    def __init__(self, quality: int = 90) -> None:
        if not 1 <= quality <= 100:
            raise CameraError(f"JPEG quality must be in [1, 100], got {quality}")
        self.quality = quality

    def __call__(self, rgb: np.ndarray) -> bytes:
        import cv2

        _check_rgb(rgb)
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise CameraError("JPEG encoding failed")
        return buf.tobytes()


class RawEncoder:
    """RGB (H, W, 3) uint8 -> its raw bytes, row-major; ``encoding`` = ``rgb8``."""

    encoding = "rgb8"

    def __call__(self, rgb: np.ndarray) -> bytes:
        _check_rgb(rgb)
        return np.ascontiguousarray(rgb).tobytes()


Encoder = JpegEncoder | RawEncoder


class Camera(ABC):
    """Base of every camera: counters, stamping and encoding; subclasses implement :meth:`capture`.

    Args:
        name: camera name (last part of its bus key, MCAP topic ``/camera/<name>``).
        clock: stamps frames at capture.
        encoder: RGB -> bytes: a :class:`JpegEncoder` or :class:`RawEncoder` (``rgb8``); None builds
            this camera its own ``JpegEncoder()`` (quality 90).
    """

    def __init__(self, name: str, clock: Clock | None = None, encoder: Encoder | None = None) -> None:
        if not name or "/" in name:
            raise CameraError(f"camera name must be non-empty without '/', got {name!r}")
        self.name = name
        self.clock = clock or WallClock()
        self.encoder: Encoder = encoder if encoder is not None else JpegEncoder()
        self.frames = 0
        self.dropped = 0
        self._seq = 0
        self._stamps: deque[int] = deque(maxlen=64)

    @abstractmethod
    def capture(self) -> np.ndarray | None:
        """One RGB image (H, W, 3) uint8 now, or None if the source had none."""

    def open(self) -> None:
        return None

    def close(self) -> None:
        return None

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def grab(self) -> CameraFrame | None:
        """Capture, stamp, encode; None (and ``dropped`` += 1) when the capture failed."""
        rgb = self.capture()
        stamp = self.clock.now_ns()
        seq = self._seq
        self._seq += 1
        if rgb is None:
            self.dropped += 1
            return None
        h, w = rgb.shape[:2]
        frame = CameraFrame(stamp, self.name, w, h, self.encoder.encoding, self.encoder(rgb), seq)
        self.frames += 1
        self._stamps.append(stamp)
        return frame

    def stats(self) -> CameraStats:
        s = self._stamps
        fps = (len(s) - 1) * NS_PER_S / (s[-1] - s[0]) if len(s) >= 2 and s[-1] > s[0] else 0.0
        return CameraStats(self.frames, self.dropped, fps)


class FrameGapCounter:
    """Counts dropped frames on the receiving side from gaps in ``CameraFrame.seq`` per camera."""

    def __init__(self) -> None:
        self._last: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self.received: dict[str, int] = {}

    def update(self, frame: CameraFrame) -> int:
        """Record a frame; returns how many frames were missing just before it."""
        last = self._last.get(frame.camera)
        gap = max(0, frame.seq - last - 1) if last is not None else 0
        self._last[frame.camera] = frame.seq
        self.dropped[frame.camera] = self.dropped.get(frame.camera, 0) + gap
        self.received[frame.camera] = self.received.get(frame.camera, 0) + 1
        return gap
