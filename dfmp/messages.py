"""Every message type on the bus, in one module, with a compact versioned binary encoding.

Wire format (little-endian)::

    magic  b"DF"   2 bytes
    version u8     WIRE_VERSION
    type    u8     MessageType
    body           type-specific: fixed header via ``struct``, then raw float64/float32 arrays
                   and length-prefixed UTF-8 strings / bytes

``decode`` raises :class:`MessageError` (one type, with the reason) for anything malformed: short
or trailing bytes, a bad magic, an unknown version or type, NaN where it is not allowed is *not*
checked here (safety does that), sizes that do not add up. Nodes drop and count such payloads.

Units: positions [rad] (or [m] for prismatic joints), velocities [rad/s], efforts [N·m], gripper
opening in [0, 1] (0 = open, 1 = closed), poses as xyz [m] + quaternion wxyz, stamps [ns] from
:class:`dfmp.clock.Clock`. Arrays are copies owned by the message (read-only views are fine).

Each message class declares its body layout once, in ``WIRE`` (:class:`WireField` rows in wire
order); ``docs/wire.md`` is rendered from it (``python -m dfmp.wire``) and a test decodes messages
with nothing but the document, and checks each fixed header against the encoder's ``struct``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum
from typing import ClassVar, TypeVar

import numpy as np

from dfmp.errors import DfmpError

MAGIC = b"DF"
WIRE_VERSION = 1
_HEAD = struct.Struct("<2sBB")


class MessageError(DfmpError):
    """A payload could not be decoded (malformed, truncated, wrong version or wrong type)."""


class MessageType(IntEnum):
    JOINT_STATE = 1
    JOINT_COMMAND = 2
    EE_POSE = 3
    CAMERA_FRAME = 4
    ACTION_CHUNK = 5
    EPISODE_EVENT = 6


class ActionSpace(IntEnum):
    """What an action vector holds, per arm: joint targets + gripper, or an EE pose + gripper."""

    JOINT = 1  # (n_joints + 1) per arm: joint targets [rad], gripper [0, 1]
    EE = 2  # 8 per arm: xyz [m], quaternion wxyz, gripper [0, 1]


ACTION_SPACE_NAMES = tuple(a.name.lower() for a in ActionSpace)
"""``("joint", "ee")``: how datasets, checkpoints and the command line name an :class:`ActionSpace`."""

EE_DIM_PER_ARM = 8
"""Width of one arm's end-effector action (:attr:`ActionSpace.EE`): xyz [m], quaternion wxyz, gripper [0, 1]."""


class EpisodeEventKind(IntEnum):
    START = 1
    KEEP = 2  # episode ended and is kept
    DISCARD = 3  # episode ended and is thrown away
    STOP = 4  # the session ends after this
    ESTOP = 5
    SUCCESS = 6  # the sim task's monitor says the task is achieved (published by dfmp.sim.node)
    REJECTED = 7  # the robot's safety layer refused a command (info: "<source>: <reason>")


# --------------------------------------------------------------------------- wire layout


@dataclass(frozen=True)
class WireField:
    """One field of a message body, in wire order (little-endian throughout).

    Attributes:
        name: the field (the message attribute of that name, or a count that sizes a later field).
        type: ``i64``, ``i32``, ``u32``, ``u16``, ``u8`` (fixed); ``f64[<count>]``, ``f32[<count>]``
            (raw IEEE-754 arrays; ``<count>`` names earlier fields, e.g. ``n`` or ``T*D``);
            ``utf8[u16]`` (u16 byte length, then UTF-8), ``utf8[u16]*k`` (k of them), ``bytes[u32]``
            (u32 length, then bytes), ``names[u32]`` (u32 byte length, then UTF-8 names joined by NUL).
        unit: physical unit, or ``count``, ``enum`` ...
        doc: what it means.
    """

    name: str
    type: str
    unit: str = ""
    doc: str = ""


FIXED_TYPES = {"i64": "q", "i32": "i", "u32": "I", "u16": "H", "u8": "B"}


# --------------------------------------------------------------------------- helpers


class _Reader:
    """Cursor over a payload that raises MessageError on any overrun."""

    __slots__ = ("buf", "pos")

    def __init__(self, buf: memoryview, pos: int) -> None:
        self.buf = buf
        self.pos = pos

    def unpack(self, st: struct.Struct) -> tuple:
        end = self.pos + st.size
        if end > len(self.buf):
            raise MessageError(f"truncated payload: need {end} bytes, have {len(self.buf)}")
        out = st.unpack_from(self.buf, self.pos)
        self.pos = end
        return out

    def take(self, n: int) -> memoryview:
        if n < 0:
            raise MessageError(f"negative length {n}")
        end = self.pos + n
        if end > len(self.buf):
            raise MessageError(f"truncated payload: need {end} bytes, have {len(self.buf)}")
        out = self.buf[self.pos : end]
        self.pos = end
        return out

    def array(self, n: int, dtype: np.dtype) -> np.ndarray:
        nbytes = n * dtype.itemsize
        return np.frombuffer(self.take(nbytes), dtype=dtype).copy()

    def string(self) -> str:
        (n,) = self.unpack(_U16)
        try:
            return bytes(self.take(n)).decode("utf-8")
        except UnicodeDecodeError as e:
            raise MessageError(f"invalid UTF-8 string: {e}") from None

    def end(self) -> None:
        if self.pos != len(self.buf):
            raise MessageError(f"{len(self.buf) - self.pos} trailing bytes after message body")


_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_F64 = np.dtype("<f8")
_F32 = np.dtype("<f4")


def _str(s: str) -> bytes:
    b = s.encode("utf-8")
    if len(b) > 0xFFFF:
        raise ValueError(f"string too long for the wire ({len(b)} bytes > 65535)")
    return _U16.pack(len(b)) + b


def _vec(a: np.ndarray | list | tuple, name: str, dtype: np.dtype = _F64) -> np.ndarray:
    arr = np.ascontiguousarray(a, dtype=dtype)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    return arr


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True, eq=False)
class JointState:
    """Measured state of a robot (all arms concatenated).

    Attributes:
        stamp_ns: capture time [ns].
        names: joint names, (n,).
        position: (n,) [rad].
        velocity: (n,) [rad/s]; zeros if unknown.
        effort: (n,) [N·m]; zeros if unknown.
        gripper: (g,) opening in [0, 1] per gripper (0 open, 1 closed); g = number of arms.
    """

    TYPE: ClassVar[MessageType] = MessageType.JOINT_STATE
    stamp_ns: int
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    gripper: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        n = len(self.names)
        object.__setattr__(self, "names", tuple(self.names))
        for attr in ("position", "velocity", "effort"):
            v = _vec(getattr(self, attr), attr)
            if v.shape != (n,):
                raise ValueError(f"JointState.{attr} has shape {v.shape}, expected ({n},) for {n} names")
            object.__setattr__(self, attr, v)
        object.__setattr__(self, "gripper", _vec(self.gripper, "gripper"))

    _H = struct.Struct("<qHH")
    WIRE: ClassVar[tuple[WireField, ...]] = (
        WireField("stamp_ns", "i64", "ns", "capture time"),
        WireField("n", "u16", "count", "number of joints"),
        WireField("g", "u16", "count", "number of grippers (one per arm)"),
        WireField("names", "names[u32]", "", "joint names"),
        WireField("position", "f64[n]", "rad (m for prismatic)", "measured joint positions"),
        WireField("velocity", "f64[n]", "rad/s", "zeros if unknown"),
        WireField("effort", "f64[n]", "N·m", "zeros if unknown"),
        WireField("gripper", "f64[g]", "[0, 1]", "opening, 0 open, 1 closed"),
    )

    def _encode(self) -> bytes:
        names = "\x00".join(self.names).encode("utf-8")
        return b"".join(
            (
                self._H.pack(self.stamp_ns, len(self.names), len(self.gripper)),
                _U32.pack(len(names)),
                names,
                self.position.tobytes(),
                self.velocity.tobytes(),
                self.effort.tobytes(),
                self.gripper.tobytes(),
            )
        )

    @classmethod
    def _decode(cls, r: _Reader) -> JointState:
        stamp, n, g = r.unpack(cls._H)
        (nb,) = r.unpack(_U32)
        raw = bytes(r.take(nb))
        try:
            names = tuple(raw.decode("utf-8").split("\x00")) if n else ()
        except UnicodeDecodeError as e:
            raise MessageError(f"invalid joint names: {e}") from None
        if len(names) != n:
            raise MessageError(f"JointState says {n} joints but carries {len(names)} names")
        return cls(stamp, names, r.array(n, _F64), r.array(n, _F64), r.array(n, _F64), r.array(g, _F64))


@dataclass(frozen=True, eq=False)
class JointCommand:
    """Joint targets for a robot (all arms concatenated), as sent to its ``command`` key.

    Attributes:
        stamp_ns: when the command was made [ns] (the watchdog uses arrival time, not this).
        position: (n,) joint targets [rad].
        gripper: (g,) gripper targets in [0, 1].
        source: who sent it (``teleop``, ``controller``, ``replay``...), for logs and the recorder.
    """

    TYPE: ClassVar[MessageType] = MessageType.JOINT_COMMAND
    stamp_ns: int
    position: np.ndarray
    gripper: np.ndarray = field(default_factory=lambda: np.zeros(0))
    source: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec(self.position, "position"))
        object.__setattr__(self, "gripper", _vec(self.gripper, "gripper"))

    _H = struct.Struct("<qHH")
    WIRE: ClassVar[tuple[WireField, ...]] = (
        WireField("stamp_ns", "i64", "ns", "when the command was made (the watchdog uses arrival time)"),
        WireField("n", "u16", "count", "number of joints"),
        WireField("g", "u16", "count", "number of grippers"),
        WireField("position", "f64[n]", "rad (m for prismatic)", "joint targets"),
        WireField("gripper", "f64[g]", "[0, 1]", "gripper targets, 0 open, 1 closed"),
        WireField("source", "utf8[u16]", "", "who sent it: teleop, controller, replay, leader:<name>"),
    )

    def _encode(self) -> bytes:
        return (
            self._H.pack(self.stamp_ns, len(self.position), len(self.gripper))
            + self.position.tobytes()
            + self.gripper.tobytes()
            + _str(self.source)
        )

    @classmethod
    def _decode(cls, r: _Reader) -> JointCommand:
        stamp, n, g = r.unpack(cls._H)
        return cls(stamp, r.array(n, _F64), r.array(g, _F64), r.string())


@dataclass(frozen=True, eq=False)
class EndEffectorPose:
    """End-effector poses of a robot's arms in the world/base frame.

    Attributes:
        stamp_ns: time of the joint state they were computed from [ns].
        frames: frame names, (k,).
        pose: (k, 7): xyz [m] then quaternion wxyz.
    """

    TYPE: ClassVar[MessageType] = MessageType.EE_POSE
    stamp_ns: int
    frames: tuple[str, ...]
    pose: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "frames", tuple(self.frames))
        p = np.ascontiguousarray(self.pose, dtype=_F64).reshape(-1, 7) if np.size(self.pose) else np.zeros((0, 7))
        if p.shape[0] != len(self.frames):
            raise ValueError(f"EndEffectorPose.pose has {p.shape[0]} rows for {len(self.frames)} frames")
        object.__setattr__(self, "pose", p)

    _H = struct.Struct("<qH")
    WIRE: ClassVar[tuple[WireField, ...]] = (
        WireField("stamp_ns", "i64", "ns", "stamp of the joint state the poses were computed from"),
        WireField("k", "u16", "count", "number of frames (one per arm)"),
        WireField("frames", "utf8[u16]*k", "", "frame names"),
        WireField("pose", "f64[7*k]", "m, unit quaternion", "(k, 7) row-major: x, y, z, qw, qx, qy, qz"),
    )

    def _encode(self) -> bytes:
        return self._H.pack(self.stamp_ns, len(self.frames)) + b"".join(_str(f) for f in self.frames) + self.pose.tobytes()

    @classmethod
    def _decode(cls, r: _Reader) -> EndEffectorPose:
        stamp, k = r.unpack(cls._H)
        frames = tuple(r.string() for _ in range(k))
        return cls(stamp, frames, r.array(7 * k, _F64).reshape(k, 7))


IMAGE_ENCODINGS = ("jpeg", "png", "rgb8", "bgr8", "mono8")


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One camera image.

    Attributes:
        stamp_ns: capture time [ns].
        camera: camera name (also the last chunk of its key).
        width, height: pixels.
        encoding: one of ``jpeg``, ``png`` (compressed) or ``rgb8``, ``bgr8``, ``mono8`` (raw, row-major).
        data: the encoded image bytes.
        seq: capture counter of this camera (gaps = dropped frames).
    """

    TYPE: ClassVar[MessageType] = MessageType.CAMERA_FRAME
    stamp_ns: int
    camera: str
    width: int
    height: int
    encoding: str
    data: bytes
    seq: int = 0

    def __post_init__(self) -> None:
        if self.encoding not in IMAGE_ENCODINGS:
            raise ValueError(f"unknown image encoding {self.encoding!r}; allowed: {IMAGE_ENCODINGS}")
        raw = {"rgb8": 3, "bgr8": 3, "mono8": 1}.get(self.encoding)
        if raw is not None and len(self.data) != self.width * self.height * raw:
            raise ValueError(
                f"{self.encoding} frame of {self.width}x{self.height} needs {self.width * self.height * raw} bytes, got {len(self.data)}"
            )

    _H = struct.Struct("<qIHHB")
    WIRE: ClassVar[tuple[WireField, ...]] = (
        WireField("stamp_ns", "i64", "ns", "capture time"),
        WireField("seq", "u32", "count", "capture counter of this camera (gaps = dropped frames)"),
        WireField("width", "u16", "px", ""),
        WireField("height", "u16", "px", ""),
        WireField("encoding", "u8", "enum", "0 jpeg, 1 png, 2 rgb8, 3 bgr8, 4 mono8 (raw: row-major, no padding)"),
        WireField("camera", "utf8[u16]", "", "camera name (the last chunk of its key)"),
        WireField("data", "bytes[u32]", "", "the encoded image"),
    )

    def _encode(self) -> bytes:
        return (
            self._H.pack(self.stamp_ns, self.seq, self.width, self.height, IMAGE_ENCODINGS.index(self.encoding))
            + _str(self.camera)
            + _U32.pack(len(self.data))
            + bytes(self.data)
        )

    @classmethod
    def _decode(cls, r: _Reader) -> CameraFrame:
        stamp, seq, w, h, enc = r.unpack(cls._H)
        if enc >= len(IMAGE_ENCODINGS):
            raise MessageError(f"unknown image encoding id {enc}")
        cam = r.string()
        (n,) = r.unpack(_U32)
        try:
            return cls(stamp, cam, w, h, IMAGE_ENCODINGS[enc], bytes(r.take(n)), seq)
        except ValueError as e:
            raise MessageError(str(e)) from None

    def to_rgb(self) -> np.ndarray:
        """Decode to an (H, W, 3) uint8 RGB array (mono is repeated on 3 channels)."""
        import cv2

        if self.encoding in ("jpeg", "png"):
            img = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise MessageError(f"camera {self.camera!r}: {self.encoding} data does not decode")
            return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        a = np.frombuffer(self.data, np.uint8)
        if self.encoding == "mono8":
            return np.repeat(a.reshape(self.height, self.width, 1), 3, axis=2)
        a = a.reshape(self.height, self.width, 3)
        return a[..., ::-1].copy() if self.encoding == "bgr8" else a.copy()


@dataclass(frozen=True, eq=False)
class ActionChunk:
    """A policy's plan: T actions spaced ``dt_ns`` apart, answering the observation of ``stamp_ns``.

    Action ``i`` is meant for time ``stamp_ns + (start_offset + i)·dt_ns`` — the controller
    indexes by time, so inference latency does not shift the plan.

    Attributes:
        stamp_ns: stamp of the newest observation the chunk answers [ns].
        dt_ns: spacing of the actions [ns] (33_333_333 at 30 Hz).
        actions: (T, D) float32 in robot units (see :class:`ActionSpace`).
        action_space: JOINT or EE.
        start_offset: index of the first action relative to ``stamp_ns`` (0 = "at the observation").
        seq: chunk counter of the policy node.
    """

    TYPE: ClassVar[MessageType] = MessageType.ACTION_CHUNK
    stamp_ns: int
    dt_ns: int
    actions: np.ndarray
    action_space: ActionSpace = ActionSpace.JOINT
    start_offset: int = 0
    seq: int = 0

    def __post_init__(self) -> None:
        a = np.ascontiguousarray(self.actions, dtype=_F32)
        if a.ndim != 2:
            raise ValueError(f"ActionChunk.actions must be (T, D), got shape {a.shape}")
        if self.dt_ns <= 0:
            raise ValueError(f"ActionChunk.dt_ns must be > 0, got {self.dt_ns}")
        object.__setattr__(self, "actions", a)
        object.__setattr__(self, "action_space", ActionSpace(self.action_space))

    def time_of(self, i: int) -> int:
        """Time action ``i`` is meant for [ns]."""
        return self.stamp_ns + (self.start_offset + i) * self.dt_ns

    _H = struct.Struct("<qqIHHBi")
    WIRE: ClassVar[tuple[WireField, ...]] = (
        WireField("stamp_ns", "i64", "ns", "stamp of the newest observation the chunk answers"),
        WireField("dt_ns", "i64", "ns", "spacing of the actions (> 0; 33 333 333 at 30 Hz)"),
        WireField("seq", "u32", "count", "chunk counter of the policy node"),
        WireField("T", "u16", "count", "number of actions"),
        WireField("D", "u16", "count", "action dimension"),
        WireField("action_space", "u8", "enum", "1 joint (per arm: joints [rad] + gripper), 2 ee (per arm: xyz [m], wxyz, gripper)"),
        WireField("start_offset", "i32", "count", "action i is meant for stamp_ns + (start_offset + i)·dt_ns"),
        WireField("actions", "f32[T*D]", "robot units", "(T, D) row-major"),
    )

    def _encode(self) -> bytes:
        t, d = self.actions.shape
        return (
            self._H.pack(self.stamp_ns, self.dt_ns, self.seq, t, d, int(self.action_space), self.start_offset)
            + self.actions.tobytes()
        )

    @classmethod
    def _decode(cls, r: _Reader) -> ActionChunk:
        stamp, dt, seq, t, d, space, off = r.unpack(cls._H)
        try:
            space_e = ActionSpace(space)
        except ValueError:
            raise MessageError(f"unknown action space id {space}") from None
        if dt <= 0:
            raise MessageError(f"ActionChunk dt_ns must be > 0, got {dt}")
        return cls(stamp, dt, r.array(t * d, _F32).reshape(t, d), space_e, off, seq)


@dataclass(frozen=True, eq=False)
class EpisodeEvent:
    """Episode control and bookkeeping (start, keep, discard, stop, e-stop).

    Attributes:
        stamp_ns: when it happened [ns].
        kind: what happened.
        episode: episode index (-1 when not about one episode).
        info: free text (task name, reason...).
    """

    TYPE: ClassVar[MessageType] = MessageType.EPISODE_EVENT
    stamp_ns: int
    kind: EpisodeEventKind
    episode: int = -1
    info: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", EpisodeEventKind(self.kind))

    _H = struct.Struct("<qBi")
    WIRE: ClassVar[tuple[WireField, ...]] = (
        WireField("stamp_ns", "i64", "ns", "when it happened"),
        WireField("kind", "u8", "enum", "1 start, 2 keep, 3 discard, 4 stop, 5 e-stop"),
        WireField("episode", "i32", "count", "episode index (-1: not about one episode)"),
        WireField("info", "utf8[u16]", "", "free text (task name, reason...)"),
    )

    def _encode(self) -> bytes:
        return self._H.pack(self.stamp_ns, int(self.kind), self.episode) + _str(self.info)

    @classmethod
    def _decode(cls, r: _Reader) -> EpisodeEvent:
        stamp, kind, ep = r.unpack(cls._H)
        try:
            kind_e = EpisodeEventKind(kind)
        except ValueError:
            raise MessageError(f"unknown episode event kind {kind}") from None
        return cls(stamp, kind_e, ep, r.string())


Message = JointState | JointCommand | EndEffectorPose | CameraFrame | ActionChunk | EpisodeEvent
MESSAGE_TYPES: dict[MessageType, type] = {
    cls.TYPE: cls for cls in (JointState, JointCommand, EndEffectorPose, CameraFrame, ActionChunk, EpisodeEvent)
}
M = TypeVar("M")


def encode(msg: Message) -> bytes:
    """Serialize a message to its wire bytes."""
    return _HEAD.pack(MAGIC, WIRE_VERSION, int(msg.TYPE)) + msg._encode()


def decode(payload: bytes | bytearray | memoryview, expect: type[M] | None = None) -> M:
    """Parse wire bytes into a message.

    Args:
        payload: the bytes received.
        expect: if given, the message must be of this type.

    Raises:
        MessageError: malformed, truncated, trailing bytes, wrong magic/version/type.
    """
    buf = memoryview(payload).cast("B") if not isinstance(payload, memoryview) else payload.cast("B")
    if len(buf) < _HEAD.size:
        raise MessageError(f"payload of {len(buf)} bytes is shorter than the {_HEAD.size}-byte header")
    magic, ver, typ = _HEAD.unpack_from(buf, 0)
    if magic != MAGIC:
        raise MessageError(f"bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if ver != WIRE_VERSION:
        raise MessageError(f"wire version {ver} is not supported (this build speaks {WIRE_VERSION})")
    try:
        cls = MESSAGE_TYPES[MessageType(typ)]
    except ValueError:
        raise MessageError(f"unknown message type id {typ}") from None
    if expect is not None and cls is not expect:
        raise MessageError(f"expected {expect.__name__}, got {cls.__name__}")
    r = _Reader(buf, _HEAD.size)
    try:
        msg = cls._decode(r)
    except MessageError:
        raise
    except (ValueError, struct.error, OverflowError) as e:
        raise MessageError(f"malformed {cls.__name__}: {e}") from None
    r.end()
    return msg  # type: ignore[return-value]
