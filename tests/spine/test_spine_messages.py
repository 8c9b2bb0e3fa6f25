"""Messages: every type round-trips; anything malformed raises MessageError and nothing else."""

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfmp import messages as m

RNG = np.random.default_rng(0)


def samples():
    return [
        m.JointState(123, ("a", "b", "c"), RNG.normal(size=3), RNG.normal(size=3), RNG.normal(size=3), np.array([0.5])),
        m.JointState(0, (), np.zeros(0), np.zeros(0), np.zeros(0)),
        m.JointCommand(456, RNG.normal(size=7), np.array([1.0, 0.0]), "teleop"),
        m.EndEffectorPose(789, ("tool0",), np.array([[0.1, 0.2, 0.3, 1, 0, 0, 0]])),
        m.CameraFrame(1, "front", 4, 2, "rgb8", bytes(range(24)), seq=9),
        m.CameraFrame(2, "wrist", 640, 480, "jpeg", b"\xff\xd8fakejpeg", seq=1),
        m.ActionChunk(10**18, 33_333_333, RNG.normal(size=(16, 7)), m.ActionSpace.JOINT, start_offset=1, seq=3),
        m.EpisodeEvent(5, m.EpisodeEventKind.DISCARD, 4, "dropped the cup"),
    ]


def fields(msg):
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in msg.__dict__.items()}


@pytest.mark.parametrize("msg", samples(), ids=lambda x: type(x).__name__)
def test_round_trip(msg):
    out = m.decode(m.encode(msg))
    assert type(out) is type(msg)
    assert fields(out) == fields(msg)


def test_expect_wrong_type_is_a_message_error():
    payload = m.encode(samples()[2])
    with pytest.raises(m.MessageError, match="expected JointState, got JointCommand"):
        m.decode(payload, expect=m.JointState)


def test_wrong_version_and_magic():
    good = bytearray(m.encode(samples()[0]))
    bad_ver = bytes(good[:2]) + bytes([m.WIRE_VERSION + 1]) + bytes(good[3:])
    with pytest.raises(m.MessageError, match="wire version"):
        m.decode(bad_ver)
    with pytest.raises(m.MessageError, match="bad magic"):
        m.decode(b"XX" + bytes(good[2:]))
    with pytest.raises(m.MessageError, match="unknown message type"):
        m.decode(bytes(good[:3]) + b"\xee" + bytes(good[4:]))


@pytest.mark.parametrize("msg", samples(), ids=lambda x: type(x).__name__)
def test_every_truncation_and_extension_is_rejected(msg):
    payload = m.encode(msg)
    for cut in range(len(payload)):
        with pytest.raises(m.MessageError):
            m.decode(payload[:cut])
    with pytest.raises(m.MessageError, match="trailing"):
        m.decode(payload + b"\x00")


def test_inconsistent_sizes_are_rejected():
    # a JointState whose joint count disagrees with its names
    payload = bytearray(m.encode(samples()[0]))
    struct.pack_into("<H", payload, 4 + 8, 2)  # n = 2 but three names follow
    with pytest.raises(m.MessageError):
        m.decode(bytes(payload))
    # a raw image whose byte count does not match width x height
    frame = bytearray(m.encode(samples()[4]))
    struct.pack_into("<H", frame, 4 + 8 + 4, 5)  # width 5
    with pytest.raises(m.MessageError, match="needs 30 bytes"):
        m.decode(bytes(frame))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_only_ever_raise_message_error(blob):
    for prefix in (b"", m.MAGIC + bytes([m.WIRE_VERSION])):
        try:
            m.decode(prefix + blob)
        except m.MessageError:
            pass


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 7), st.integers(0, 10_000), st.binary(min_size=1, max_size=4))
def test_corrupted_valid_payloads_never_crash(which, pos, junk):
    payload = bytearray(m.encode(samples()[which]))
    pos %= len(payload)
    payload[pos : pos + len(junk)] = junk
    try:
        m.decode(bytes(payload))
    except m.MessageError:
        pass


def test_constructor_validation_names_the_problem():
    with pytest.raises(ValueError, match=r"expected \(2,\)"):
        m.JointState(0, ("a", "b"), np.zeros(3), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="unknown image encoding"):
        m.CameraFrame(0, "c", 1, 1, "yuv", b"x")
    with pytest.raises(ValueError, match=r"\(T, D\)"):
        m.ActionChunk(0, 1, np.zeros(3))


def test_chunk_time_indexing():
    c = m.ActionChunk(1_000, 10, np.zeros((4, 2)), start_offset=2)
    assert [c.time_of(i) for i in range(4)] == [1_020, 1_030, 1_040, 1_050]


def test_camera_frame_decodes_jpeg_to_rgb():
    import cv2

    img = np.zeros((8, 12, 3), np.uint8)
    img[..., 0] = 255  # red in RGB
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    frame = m.decode(m.encode(m.CameraFrame(0, "c", 12, 8, "jpeg", jpg.tobytes())))
    rgb = frame.to_rgb()
    assert rgb.shape == (8, 12, 3) and rgb[..., 0].mean() > 240 and rgb[..., 2].mean() < 15
