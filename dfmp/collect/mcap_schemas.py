"""What an episode MCAP file holds: one channel per stream, each protobuf with its schema in the file.

Every stream is written once, in protobuf (``message_encoding = "protobuf"``), with the schema
(a ``FileDescriptorSet``) in the file, so any MCAP tool (Foxglove, ``mcap`` + the protobuf decoder
factory) decodes every channel, and ``recover`` / ``export`` / ``replay`` read the same channels::

    /state, /objects      foxglove.JointStates     joints: name, position [rad], velocity [rad/s],
                                                   effort [N·m]; grippers last, named gripper<i>
                                                   (position = opening in [0, 1])
    /command, /leader     dfmp.JointCommand        timestamp, position (n,) [rad], gripper (g,), source
    /ee_pose              foxglove.PosesInFrame    frame "world"; the frame names are the channel's
                                                   ``frames`` metadata (JSON list)
    /events               dfmp.EpisodeEvent        timestamp, kind (number), kind_name, episode, info
    /camera/<name>        foxglove.CompressedImage MCAP ``sequence`` = frame seq; channel metadata
                                                   holds camera, width, height

dfmp's own schemas (where no Foxglove schema fits: a command's source, an event's kind)::

    package dfmp;  import "google/protobuf/timestamp.proto";
    message JointCommand { google.protobuf.Timestamp timestamp = 1; repeated double position = 2;
                           repeated double gripper = 3; string source = 4; }
    message EpisodeEvent { google.protobuf.Timestamp timestamp = 1; int32 kind = 2; string kind_name = 3;
                           int32 episode = 4; string info = 5; }

``log_time`` is when the recorder received a message [ns], ``publish_time`` its capture stamp.
Episode metadata is an MCAP Metadata record named ``dfmp.episode`` (written at open), and
``dfmp.episode_end`` (written last, at close).

Older files (recording format 1) wrote each stream twice: Foxglove channels plus ``/raw/<stream>``
channels of dfmp wire bytes (``message_encoding = "dfmp"``); readers take the ``/raw`` channels of
such a file (:func:`is_legacy_channel`).
"""

from __future__ import annotations

import functools
import json
import re
from enum import Enum

import numpy as np

from dfmp.clock import NS_PER_S
from dfmp.messages import (
    CameraFrame,
    EndEffectorPose,
    EpisodeEvent,
    EpisodeEventKind,
    JointCommand,
    JointState,
)

RAW_ENCODING = "dfmp"  # format 1 only
RAW_PREFIX = "/raw"  # format 1 only
CAMERA_PREFIX = "/camera/"
META_EPISODE = "dfmp.episode"
META_EPISODE_END = "dfmp.episode_end"
META_RECOVERY = "dfmp.recovery"
PROFILE = "dfmp"
RECORDING_FORMAT = 2  # 1: Foxglove + /raw dfmp channels; 2: one protobuf channel per stream
_GRIPPER = re.compile(r"gripper\d+$")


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
        """The stream's format-1 ``/raw`` channel."""
        return RAW_PREFIX + self.value


SCHEMA_OF = {
    Stream.STATE: "foxglove.JointStates",
    Stream.OBJECTS: "foxglove.JointStates",
    Stream.COMMAND: "dfmp.JointCommand",
    Stream.LEADER: "dfmp.JointCommand",
    Stream.EE_POSE: "foxglove.PosesInFrame",
    Stream.EVENTS: "dfmp.EpisodeEvent",
    Stream.CAMERA: "foxglove.CompressedImage",
}
"""Stream -> the protobuf message (schema) name its channel carries."""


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


def is_legacy_channel(message_encoding: str, topic: str) -> bool:
    """True for a format-1 ``/raw`` channel of dfmp wire bytes."""
    return message_encoding == RAW_ENCODING and topic.startswith(RAW_PREFIX)


# ---------------------------------------------------------------- schemas (FileDescriptorSets)


def _dfmp_file():
    """The FileDescriptorProto of dfmp's own recording messages (see the module docstring)."""
    from google.protobuf import descriptor_pb2 as d

    F = d.FieldDescriptorProto  # noqa: N806
    f = d.FileDescriptorProto(name="dfmp/recording.proto", package="dfmp", syntax="proto3",
                              dependency=["google/protobuf/timestamp.proto"])

    def add(msg, name: str, number: int, typ: int, repeated: bool = False, type_name: str = "") -> None:
        label = F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL
        msg.field.add(name=name, number=number, type=typ, label=label, **({"type_name": type_name} if type_name else {}))

    m = f.message_type.add(name="JointCommand")
    add(m, "timestamp", 1, F.TYPE_MESSAGE, type_name=".google.protobuf.Timestamp")
    add(m, "position", 2, F.TYPE_DOUBLE, repeated=True)
    add(m, "gripper", 3, F.TYPE_DOUBLE, repeated=True)
    add(m, "source", 4, F.TYPE_STRING)
    e = f.message_type.add(name="EpisodeEvent")
    add(e, "timestamp", 1, F.TYPE_MESSAGE, type_name=".google.protobuf.Timestamp")
    add(e, "kind", 2, F.TYPE_INT32)
    add(e, "kind_name", 3, F.TYPE_STRING)
    add(e, "episode", 4, F.TYPE_INT32)
    add(e, "info", 5, F.TYPE_STRING)
    return f


@functools.cache
def schema_data(name: str) -> bytes:
    """The serialized ``FileDescriptorSet`` of message ``name`` (a Foxglove or a dfmp schema)."""
    from google.protobuf import descriptor_pb2, timestamp_pb2

    if name.startswith("foxglove."):
        import foxglove.messages as fm

        return bytes(getattr(fm, name.split(".", 1)[1]).get_schema().data)
    ts = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
    return descriptor_pb2.FileDescriptorSet(file=[ts, _dfmp_file()]).SerializeToString()


@functools.cache
def message_class(name: str) -> type:
    """The protobuf runtime class of message ``name``, built from :func:`schema_data` (what a reader does)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data(name))
    pool = descriptor_pool.DescriptorPool()
    by_name = {f.name: f for f in fds.file}

    def add(f) -> None:
        for dep in f.dependency:
            if dep in by_name:
                add(by_name.pop(dep))
        pool.Add(f)

    while by_name:
        add(by_name.popitem()[1])
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


# ---------------------------------------------------------------- dfmp message <-> protobuf


def _stamp(pb, stamp_ns: int) -> None:
    pb.timestamp.seconds, pb.timestamp.nanos = int(stamp_ns // NS_PER_S), int(stamp_ns % NS_PER_S)


def _ns(pb) -> int:
    return int(pb.timestamp.seconds) * NS_PER_S + int(pb.timestamp.nanos)


def channel_metadata(msg: object, stream: Stream) -> dict[str, str]:
    """What a stream's channel records once (camera name and size, end-effector frame names)."""
    if stream is Stream.CAMERA and isinstance(msg, CameraFrame):
        return {"camera": msg.camera, "width": str(msg.width), "height": str(msg.height)}
    if stream is Stream.EE_POSE and isinstance(msg, EndEffectorPose):
        return {"frames": json.dumps(list(msg.frames))}
    return {}


def encode_record(msg: object, stream: Stream, names: tuple[str, ...] = ()) -> bytes:
    """Protobuf bytes of a dfmp message in its stream's schema (:data:`SCHEMA_OF`).

    ``names``: joint names for a JointState stream whose message carries none of the right length.
    """
    pb = message_class(SCHEMA_OF[stream])()
    _stamp(pb, msg.stamp_ns)  # type: ignore[attr-defined]
    if SCHEMA_OF[stream] == "foxglove.JointStates":
        jn = msg.names if len(msg.names) == len(msg.position) else names  # type: ignore[attr-defined]
        add = pb.joints.add  # Python floats (.tolist()): a numpy scalar per field costs protobuf 3x the time
        for n, q, qd, tau in zip(jn, msg.position.tolist(), msg.velocity.tolist(), msg.effort.tolist(), strict=True):  # type: ignore[attr-defined]
            add(name=n, position=q, velocity=qd, effort=tau)
        for i, g in enumerate(msg.gripper.tolist()):  # type: ignore[attr-defined]
            add(name=f"gripper{i}", position=g)
    elif stream in (Stream.COMMAND, Stream.LEADER):
        pb.position.extend(msg.position.tolist())  # type: ignore[attr-defined]
        pb.gripper.extend(msg.gripper.tolist())  # type: ignore[attr-defined]
        pb.source = msg.source  # type: ignore[attr-defined]
    elif stream is Stream.EE_POSE:
        pb.frame_id = "world"
        for p in msg.pose.tolist():  # type: ignore[attr-defined]
            pose = pb.poses.add()
            pose.position.x, pose.position.y, pose.position.z = p[0], p[1], p[2]
            pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z = p[3], p[4], p[5], p[6]
    elif stream is Stream.EVENTS:
        pb.kind, pb.kind_name, pb.episode, pb.info = int(msg.kind), msg.kind.name, msg.episode, msg.info  # type: ignore[attr-defined]
    elif stream is Stream.CAMERA:
        pb.frame_id, pb.data, pb.format = msg.camera, msg.data, msg.encoding  # type: ignore[attr-defined]
    return pb.SerializeToString()


def decode_record(stream: Stream, pb, metadata: dict[str, str], sequence: int = 0):
    """The dfmp message a decoded protobuf record (``pb``) of ``stream`` was written from.

    ``metadata``: the channel's metadata; ``sequence``: the record's MCAP sequence (camera frame seq).
    """
    t = _ns(pb)
    if SCHEMA_OF[stream] == "foxglove.JointStates":
        joints = list(pb.joints)
        k = len(joints)
        while k and _GRIPPER.match(joints[k - 1].name):
            k -= 1
        arm, grip = joints[:k], joints[k:]
        return JointState(t, tuple(j.name for j in arm), np.array([j.position for j in arm]), np.array([j.velocity for j in arm]),
                          np.array([j.effort for j in arm]), np.array([j.position for j in grip]))
    if stream in (Stream.COMMAND, Stream.LEADER):
        return JointCommand(t, np.array(pb.position, dtype=float), np.array(pb.gripper, dtype=float), pb.source)
    if stream is Stream.EE_POSE:
        frames = tuple(json.loads(metadata.get("frames", "[]")))
        pose = np.array([[p.position.x, p.position.y, p.position.z, p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z]
                         for p in pb.poses]).reshape(-1, 7)
        if len(frames) != pose.shape[0]:
            frames = tuple(f"frame{i}" for i in range(pose.shape[0]))
        return EndEffectorPose(t, frames, pose)
    if stream is Stream.EVENTS:
        return EpisodeEvent(t, EpisodeEventKind(pb.kind), pb.episode, pb.info)
    return CameraFrame(t, pb.frame_id or metadata.get("camera", ""), int(metadata.get("width", 0)), int(metadata.get("height", 0)),
                       pb.format, bytes(pb.data), sequence)


def stream_of_topic(topic: str) -> Stream | None:
    """The stream a (format 2) channel topic carries; None for an unknown topic."""
    if topic.startswith(CAMERA_PREFIX):
        return Stream.CAMERA
    try:
        s = Stream(topic)
    except ValueError:
        return None
    return None if s is Stream.CAMERA else s
