"""Cameras: video-file capture through OpenCV, sim renders, JPEG, stamps, fps and drop counters."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dfmp.clock import SimClock
from dfmp.collect.errors import CameraError
from dfmp.robots.cameras import (
    FrameGapCounter,
    JpegEncoder,
    OpenCVCamera,
    RawEncoder,
    RealSenseCamera,
    SimCamera,
)


def _video(path: Path, n: int = 6, w: int = 64, h: int = 48) -> None:
    import cv2

    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (w, h))
    assert vw.isOpened()
    for k in range(n):
        img = np.zeros((h, w, 3), np.uint8)
        img[..., 2] = 40 * k  # red channel in BGR order
        vw.write(img)
    vw.release()


def test_opencv_file_capture_jpeg_and_counters(tmp_path: Path) -> None:
    path = tmp_path / "v.avi"
    _video(path)
    clock = SimClock(1000)
    with OpenCVCamera(str(path), name="front", width=32, height=24, clock=clock) as cam:
        frames = []
        for _ in range(8):
            clock.advance_ns(33_333_333)
            frames.append(cam.grab())
    got = [f for f in frames if f is not None]
    assert len(got) == 6 and frames[-1] is None
    st = cam.stats()
    assert st.frames == 6 and st.dropped == 2 and st.fps == pytest.approx(30.0, rel=1e-6)
    f = got[3]
    assert (f.width, f.height, f.encoding, f.camera, f.seq) == (32, 24, "jpeg", "front", 3)
    rgb = f.to_rgb()
    assert rgb.shape == (24, 32, 3) and abs(int(rgb[..., 0].mean()) - 120) < 10 and rgb[..., 2].mean() < 10
    assert got[1].stamp_ns - got[0].stamp_ns == 33_333_333


def test_sim_camera_and_gap_counter() -> None:
    img = np.zeros((10, 12, 3), np.uint8)
    img[:, :6] = 255
    frames = iter([img, None, img, img])
    cam = SimCamera("wrist", lambda: next(frames), clock=SimClock(), encoder=RawEncoder())
    out = [cam.grab() for _ in range(4)]
    assert out[1] is None and cam.dropped == 1
    np.testing.assert_array_equal(out[0].to_rgb(), img)
    gaps = FrameGapCounter()
    assert [gaps.update(f) for f in out if f is not None] == [0, 1, 0]
    assert gaps.dropped["wrist"] == 1
    jpeg = JpegEncoder(quality=95)(img)
    assert jpeg[:2] == b"\xff\xd8"


def test_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match="cannot open"):
        OpenCVCamera(str(tmp_path / "missing.avi")).open()
    with pytest.raises(CameraError, match="quality"):
        JpegEncoder(quality=0)
    try:
        import pyrealsense2  # noqa: F401
    except ImportError:
        with pytest.raises(CameraError, match="pyrealsense2"):
            RealSenseCamera().open()


def test_each_camera_builds_its_own_default_encoder() -> None:
    a, b = SimCamera("a", lambda: None), SimCamera("b", lambda: None)
    assert isinstance(a.encoder, JpegEncoder) and a.encoder.quality == 90
    assert a.encoder is not b.encoder  # no shared default instance
    a.encoder.quality = 50
    assert b.encoder.quality == 90 and OpenCVCamera("x.avi").encoder.quality == 90
    with pytest.raises(CameraError, match="uint8"):
        RawEncoder()(np.zeros((2, 2, 3), np.float32))


class _FakeRealSense:
    """pyrealsense2's API as RealSenseCamera uses it (config, pipeline, stream/format enums, frames), with
    one connected device of serial ``SERIAL`` whose colour stream yields ``image``."""

    SERIAL = "123622270802"

    def __init__(self, image: np.ndarray) -> None:
        fake = self
        self.image, self.started = image, []
        self.stream = type("stream", (), {"color": "color"})
        self.format = type("format", (), {"rgb8": "rgb8"})

        class config:
            def __init__(self) -> None:
                self.serial, self.streams = None, []

            def enable_device(self, serial: str) -> None:
                self.serial = serial

            def enable_stream(self, *args) -> None:
                self.streams.append(args)

        class _Color:
            def get_data(self):
                return fake.image

            def __bool__(self) -> bool:
                return True

        class _Frames:
            def get_color_frame(self):
                return _Color()

        class pipeline:
            def start(self, cfg: config) -> None:
                if cfg.serial not in (None, fake.SERIAL):
                    raise RuntimeError(f"No device connected with serial {cfg.serial}")
                fake.started.append((cfg.serial, cfg.streams))

            def poll_for_frames(self):
                return _Frames()

            def stop(self) -> None:
                pass

        self.config, self.pipeline = config, pipeline


def test_camera_option_takes_a_realsense_serial(monkeypatch) -> None:
    import sys

    from dfmp.robots.cameras.node import open_camera, parse_camera_option

    yy, xx = np.mgrid[0:48, 0:64]
    img = np.stack([xx * 4, yy * 5, 255 - xx * 4], axis=-1).astype(np.uint8)  # smooth: JPEG keeps it closely
    fake = _FakeRealSense(img)
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake)
    name, src = parse_camera_option(f"wrist=realsense:{fake.SERIAL}")
    assert (name, src) == ("wrist", f"realsense:{fake.SERIAL}")
    cam = open_camera(name, src, width=64, height=48, fps=30)
    assert isinstance(cam, RealSenseCamera) and cam.serial == fake.SERIAL
    with cam:
        frame = cam.grab()
    assert fake.started == [(fake.SERIAL, [("color", 64, 48, "rgb8", 30)])]
    assert frame.camera == "wrist" and (frame.width, frame.height) == (64, 48)
    assert np.abs(frame.to_rgb().astype(int) - img).mean() < 3  # the fake device's image, through JPEG
    first = open_camera("front", parse_camera_option("front=realsense")[1])
    assert isinstance(first, RealSenseCamera) and first.serial is None  # the first device
    first.open()
    assert fake.started[-1][0] is None
    with pytest.raises(CameraError, match="cannot start RealSense 999"):
        open_camera("wrist", "realsense:999").open()
    assert isinstance(open_camera("front", parse_camera_option("front=0")[1]), OpenCVCamera)
    for bad in ("wrist=realsense:", "wrist=realsense:12-34", "wrist"):
        with pytest.raises(CameraError, match="--camera"):
            parse_camera_option(bad)
