"""Cameras: OpenCV (V4L2 device or file), RealSense (optional), and simulator renders -> CameraFrame."""

from collect.cameras.base import Camera, CameraStats, Encoder, FrameGapCounter, JpegEncoder, RawEncoder
from collect.cameras.opencv import OpenCVCamera
from collect.cameras.realsense import RealSenseCamera
from collect.cameras.sim import SimCamera

__all__ = [
    "Camera", "CameraStats", "Encoder", "FrameGapCounter", "JpegEncoder", "OpenCVCamera", "RawEncoder", "RealSenseCamera", "SimCamera",
]
