"""Cameras: OpenCV (V4L2 device or file), RealSense (optional), and simulator renders -> CameraFrame."""

from dfmp.robots.cameras.base import Camera, CameraStats, Encoder, FrameGapCounter, JpegEncoder, RawEncoder
from dfmp.robots.cameras.opencv import OpenCVCamera
from dfmp.robots.cameras.realsense import RealSenseCamera
from dfmp.robots.cameras.sim import SimCamera

__all__ = [
    "Camera", "CameraStats", "Encoder", "FrameGapCounter", "JpegEncoder", "OpenCVCamera", "RawEncoder", "RealSenseCamera", "SimCamera",
]
