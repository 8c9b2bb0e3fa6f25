"""The camera node: one real camera on the bus, for ``dfmp collect`` and ``dfmp deploy``.

    dfmp/<rid>/camera/<name>   CameraFrame (JPEG) at ``fps``; a file loops

Both commands take the same option, ``--camera NAME=SOURCE`` (:func:`parse_camera_option`), SOURCE one of
``0`` (a V4L2 index, OpenCV), ``clip.mp4`` (a video file, looped), ``realsense`` (the first Intel RealSense)
or ``realsense:SERIAL`` (that RealSense's colour stream); :func:`open_camera` builds the camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dfmp.bus import BusConfig, Node, keys
from dfmp.clock import WallClock
from dfmp.robots.errors import CameraError

REALSENSE = "realsense"
"""SOURCE prefix of an Intel RealSense: ``realsense`` (first device) or ``realsense:SERIAL``."""


def realsense_serial(source: str) -> str | None:
    """The serial of a ``realsense:SERIAL`` source ('' for plain ``realsense``: the first device), None when
    ``source`` is no RealSense; a malformed serial raises CameraError."""
    kind, sep, serial = source.partition(":")
    if kind != REALSENSE:
        return None
    if sep and not serial.isalnum():
        raise CameraError(f"--camera {source!r}: a RealSense serial is letters and digits (e.g. realsense:123622270802; "
                          f"`rs-enumerate-devices -s` lists them), got {serial!r}")
    return serial


def parse_camera_option(text: str) -> tuple[str, str]:
    """``front=0``, ``front=clip.mp4``, ``wrist=realsense`` or ``wrist=realsense:SERIAL`` -> (name, source);
    anything else raises CameraError."""
    name, sep, src = text.partition("=")
    if not sep or not name or not src or "/" in name:
        raise CameraError(f"--camera must look like front=0, front=clip.mp4 or wrist=realsense:SERIAL, got {text!r}")
    realsense_serial(src)
    return name, src


def open_camera(name: str, source: str, width: int = 0, height: int = 0, fps: float = 30.0) -> Any:
    """The camera a ``--camera`` SOURCE names (not yet opened): a :class:`~dfmp.robots.cameras.RealSenseCamera`
    for ``realsense[:SERIAL]`` (colour stream at width × height [px], default 640 × 480), else an
    :class:`~dfmp.robots.cameras.OpenCVCamera` (a V4L2 index, or a video file that loops); 0 = the source's size."""
    from dfmp.robots.cameras import OpenCVCamera, RealSenseCamera

    serial = realsense_serial(source)
    if serial is not None:
        return RealSenseCamera(serial or None, name=name, width=width or 640, height=height or 480, fps=int(round(fps)))
    return OpenCVCamera(source, name=name, width=width or None, height=height or None, fps=fps,
                        loop=not str(source).isdigit())


@dataclass(frozen=True)
class CameraNodeConfig:
    """Camera node: robot id, camera name, source (a ``--camera`` SOURCE: V4L2 index, video file (looped),
    ``realsense[:SERIAL]``), rate [Hz], size [px] (0: the source's; a RealSense's default 640 × 480)."""

    robot_id: str
    name: str
    source: str
    fps: float = 30.0
    width: int = 0
    height: int = 0


def run_camera_node(config: CameraNodeConfig, bus: BusConfig | None = None, ready: Any = None) -> None:
    """Process: the camera of ``config.source`` (:func:`open_camera`) published at ``fps`` on ``camera/<name>``."""
    from dfmp.rate import RateLoop

    c = config
    cam = open_camera(c.name, c.source, c.width, c.height, c.fps)
    with cam, Node(c.name, kind="camera", robot_id=c.robot_id, config=bus) as node:
        # this thread may wait on a slow subscriber (no frame lost); viewers get a copy that never waits
        pub = node.publisher(keys.camera(c.robot_id, c.name), block=True, display_hz=keys.DISPLAY_CAMERA_HZ)
        if ready is not None:
            ready.set()
        loop = RateLoop(c.fps, WallClock())
        while not node.stopping:
            loop.sleep()
            f = cam.grab()
            if f is not None:
                pub.put(f)
