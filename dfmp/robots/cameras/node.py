"""The camera node: one OpenCV camera (V4L2 index or video file) on the bus, for ``dfmp collect`` and ``dfmp deploy``.

    dfmp/<rid>/camera/<name>   CameraFrame (JPEG) at ``fps``; a file loops

Both commands take the same option, ``--camera NAME=SOURCE`` (:func:`parse_camera_option`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dfmp.bus import BusConfig, Node, keys
from dfmp.clock import WallClock
from dfmp.robots.errors import CameraError


def parse_camera_option(text: str) -> tuple[str, str]:
    """``front=0`` or ``front=clip.mp4`` -> (name, source); anything else raises CameraError."""
    name, sep, src = text.partition("=")
    if not sep or not name or not src or "/" in name:
        raise CameraError(f"--camera must look like front=0 or front=clip.mp4, got {text!r}")
    return name, src


@dataclass(frozen=True)
class CameraNodeConfig:
    """Camera node: robot id, camera name, source (V4L2 index or video file; files loop), rate [Hz],
    size [px] (0: the source's)."""

    robot_id: str
    name: str
    source: str
    fps: float = 30.0
    width: int = 0
    height: int = 0


def run_camera_node(config: CameraNodeConfig, bus: BusConfig | None = None, ready: Any = None) -> None:
    """Process: an OpenCV camera published at ``fps`` on ``camera/<name>``."""
    from dfmp.rate import RateLoop
    from dfmp.robots.cameras import OpenCVCamera

    c = config
    cam = OpenCVCamera(c.source, name=c.name, width=c.width or None, height=c.height or None, fps=c.fps,
                       loop=not str(c.source).isdigit())
    with cam, Node(c.name, kind="camera", robot_id=c.robot_id, config=bus) as node:
        pub = node.publisher(keys.camera(c.robot_id, c.name))
        if ready is not None:
            ready.set()
        loop = RateLoop(c.fps, WallClock())
        while not node.stopping:
            loop.sleep()
            f = cam.grab()
            if f is not None:
                pub.put(f)
