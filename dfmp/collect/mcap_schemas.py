"""What an episode MCAP file holds: topics, Foxglove schemas, and the conversions to them.

Every stream is written twice, except cameras (written once, as images are large):

    /state, /command, /leader      foxglove.JointStates (protobuf)   — for Foxglove's plots
    /ee_pose                       foxglove.PosesInFrame             — 3D panel
    /objects                       foxglove.JointStates              — task object state vector
    /events                        foxglove.Log
    /camera/<name>                 foxglove.CompressedImage; MCAP ``sequence`` = frame seq,
                                   channel metadata holds camera, width, height
    /raw/<stream>                  dfmp wire bytes (``message_encoding = "dfmp"``), lossless —
                                   what export reads

``log_time`` is when the recorder received a message [ns], ``publish_time`` its capture stamp.
Episode metadata is an MCAP Metadata record named ``dfmp.episode`` (written at open), and
``dfmp.episode_end`` (written at close).
"""

from __future__ import annotations

from enum import Enum

from dfmp.clock import NS_PER_S
from dfmp.messages import CameraFrame, EndEffectorPose, EpisodeEvent, JointCommand, JointState

RAW_ENCODING = "dfmp"
RAW_PREFIX = "/raw"
CAMERA_PREFIX = "/camera/"
META_EPISODE = "dfmp.episode"
META_EPISODE_END = "dfmp.episode_end"
META_RECOVERY = "dfmp.recovery"
PROFILE = "dfmp"


class Stream(Enum):
    """A recorded stream and its topic; cameras are ``/camera/<name>``."""

    STATE = "/state"
    COMMAND = "/command"
    LEADER = "/leader"
    EE_POSE = "/ee_pose"
    OBJECTS = "/objects"
    EVENTS = "/events"
    CAMERA = "/camera"

    @property
    def raw_topic(self) -> str:
        return RAW_PREFIX + self.value


def default_stream(msg: object) -> Stream:
    """The stream a message goes to when none is named (leader readings must be named)."""
    if isinstance(msg, JointState):
        return Stream.STATE
    if isinstance(msg, JointCommand):
        return Stream.LEADER if msg.source.startswith("leader") else Stream.COMMAND
    if isinstance(msg, EndEffectorPose):
        return Stream.EE_POSE
    if isinstance(msg, CameraFrame):
        return Stream.CAMERA
    if isinstance(msg, EpisodeEvent):
        return Stream.EVENTS
    raise TypeError(f"no recorder stream for {type(msg).__name__}")


def _stamp(stamp_ns: int):
    import foxglove.messages as fm

    return fm.Timestamp(sec=int(stamp_ns // NS_PER_S), nsec=int(stamp_ns % NS_PER_S))


def foxglove_schema(stream: Stream):
    """The foxglove-sdk message class for a stream (its ``get_schema()`` gives name/encoding/data)."""
    import foxglove.messages as fm

    return {
        Stream.STATE: fm.JointStates,
        Stream.COMMAND: fm.JointStates,
        Stream.LEADER: fm.JointStates,
        Stream.OBJECTS: fm.JointStates,
        Stream.EE_POSE: fm.PosesInFrame,
        Stream.EVENTS: fm.Log,
        Stream.CAMERA: fm.CompressedImage,
    }[stream]


def to_foxglove(msg: object, names: tuple[str, ...] = ()) -> bytes:
    """Protobuf bytes of a dfmp message in its Foxglove schema.

    Joint vectors are named from ``msg.names`` (JointState) or ``names``; grippers are
    appended as ``gripper<i>``.
    """
    import foxglove.messages as fm

    if isinstance(msg, JointState | JointCommand):
        q = msg.position
        jn = msg.names if isinstance(msg, JointState) else names
        if len(jn) != len(q):
            jn = tuple(f"joint{i}" for i in range(len(q)))
        joints = [fm.JointState(name=n, position=float(v)) for n, v in zip(jn, q, strict=True)]
        joints += [fm.JointState(name=f"gripper{i}", position=float(v)) for i, v in enumerate(msg.gripper)]
        return fm.JointStates(timestamp=_stamp(msg.stamp_ns), joints=joints).encode()
    if isinstance(msg, EndEffectorPose):
        poses = [
            fm.Pose(position=fm.Vector3(x=p[0], y=p[1], z=p[2]), orientation=fm.Quaternion(w=p[3], x=p[4], y=p[5], z=p[6]))
            for p in msg.pose.tolist()
        ]
        return fm.PosesInFrame(timestamp=_stamp(msg.stamp_ns), frame_id="world", poses=poses).encode()
    if isinstance(msg, CameraFrame):
        return fm.CompressedImage(timestamp=_stamp(msg.stamp_ns), frame_id=msg.camera, data=msg.data, format=msg.encoding).encode()
    if isinstance(msg, EpisodeEvent):
        return fm.Log(timestamp=_stamp(msg.stamp_ns), level=fm.LogLevel.Info, message=f"{msg.kind.name} episode {msg.episode} {msg.info}".strip(), name="dfmp").encode()
    raise TypeError(f"no Foxglove conversion for {type(msg).__name__}")


# ---------------------------------------------------------------- reading CompressedImage back


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = v = 0
    while True:
        b = buf[i]
        i += 1
        v |= (b & 0x7F) << shift
        if not b & 0x80:
            return v, i
        shift += 7


def protobuf_records(buf: bytes) -> list[tuple[int, int | bytes]]:
    """Top-level fields of a protobuf message in order (varint, fixed and length-delimited)."""
    out: list[tuple[int, int | bytes]] = []
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _varint(buf, i)
        elif wire == 2:
            n, i = _varint(buf, i)
            v, i = bytes(buf[i : i + n]), i + n
        elif wire in (1, 5):
            n = 8 if wire == 1 else 4
            v, i = bytes(buf[i : i + n]), i + n
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        out.append((num, v))
    return out


def protobuf_fields(buf: bytes) -> dict[int, int | bytes]:
    """Top-level fields as {number: value} (the last one wins, as protobuf does for scalars)."""
    return dict(protobuf_records(buf))


def camera_frame_from_foxglove(data: bytes, sequence: int, width: int, height: int) -> CameraFrame:
    """Rebuild the :class:`CameraFrame` a ``foxglove.CompressedImage`` record was written from."""
    f = protobuf_fields(data)  # 1 timestamp, 2 data, 3 format, 4 frame_id
    ts = protobuf_fields(f.get(1, b""))  # type: ignore[arg-type]
    stamp = int(ts.get(1, 0)) * NS_PER_S + int(ts.get(2, 0))
    return CameraFrame(stamp, f.get(4, b"").decode(), width, height, f.get(3, b"").decode(), f.get(2, b""), sequence)  # type: ignore[union-attr]
