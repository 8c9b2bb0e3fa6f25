"""The cameras moved to :mod:`dfmp.robots.cameras` (deploy launches camera nodes too, and never imports
collect); this name re-exports them for collect's modules."""

from dfmp.robots.cameras import (
    Camera,
    CameraStats,
    Encoder,
    FrameGapCounter,
    JpegEncoder,
    OpenCVCamera,
    RawEncoder,
    RealSenseCamera,
    SimCamera,
)

__all__ = [
    "Camera", "CameraStats", "Encoder", "FrameGapCounter", "JpegEncoder", "OpenCVCamera", "RawEncoder", "RealSenseCamera", "SimCamera",
]
