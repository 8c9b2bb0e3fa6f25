"""Cameras: OpenCV (V4L2 device or file), RealSense (optional), and simulator renders -> CameraFrame."""

from dfmp.collect.cameras.base import Camera, CameraStats, Encoder, FrameGapCounter, JpegEncoder, RawEncoder
from dfmp.collect.cameras.opencv import OpenCVCamera
from dfmp.collect.cameras.realsense import RealSenseCamera
from dfmp.collect.cameras.sim import SimCamera

__all__ = [
    "Camera", "CameraStats", "Encoder", "FrameGapCounter", "JpegEncoder", "OpenCVCamera", "RawEncoder", "RealSenseCamera", "SimCamera",
]
