"""A simulator camera: any callable that renders an RGB frame (e.g. a MuJoCo renderer)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dfmp.clock import Clock
from dfmp.robots.cameras.base import Camera, Encoder
from dfmp.robots.errors import CameraError


class SimCamera(Camera):
    """Args: render — returns an (H, W, 3) uint8 RGB array (or None when it has no frame)."""

    def __init__(self, name: str, render: Callable[[], np.ndarray | None], clock: Clock | None = None, encoder: Encoder | None = None) -> None:
        if not callable(render):
            raise CameraError(f"SimCamera {name!r}: render must be callable, got {type(render).__name__}")
        super().__init__(name, clock, encoder)
        self.render = render

    def capture(self) -> np.ndarray | None:
        img = self.render()
        return None if img is None else np.asarray(img, dtype=np.uint8)
