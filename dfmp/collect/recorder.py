"""Episode recorder: dfmp messages in, one MCAP file per episode out (see :mod:`dfmp.collect.mcap_schemas`).

:class:`EpisodeRecorder` is the component (synchronous ``write``); :class:`QueuedRecorder` puts a
bounded queue and a writer thread in front of it so bus callbacks never block (a full queue
drops the message and counts it); :class:`EpisodeFiles` numbers ``episode_NNNN.mcap`` files in a
directory and handles keep / discard / resume.

Chunks are closed and flushed to the OS at least every ``flush_period_s`` (wall time), so a
crash loses at most that much; ``dfmp recover`` rebuilds the index of such a file.
"""

from __future__ import annotations

import json
import queue
import re
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

from dfmp import __version__
from dfmp.collect.errors import RecorderError
from dfmp.collect.mcap_schemas import (
    CAMERA_PREFIX,
    META_EPISODE,
    META_EPISODE_END,
    PROFILE,
    RAW_ENCODING,
    Stream,
    default_stream,
    foxglove_schema,
    to_foxglove,
)
from dfmp.messages import CameraFrame, Message, encode


@dataclass(frozen=True)
class EpisodeMetadata:
    """What an episode file says about itself (the ``dfmp.episode`` metadata record).

    Attributes:
        robot: robot name (``ur5``, ``panda``, ``panda_bimanual``).
        task: task name.
        episode: episode index in its dataset.
        control_hz: control rate the data is meant to be resampled to [Hz].
        leader: leader name (``gello``, ``scripted``).
        joint_names: (n,) follower joint names, all arms concatenated.
        n_arms: number of arms (grippers).
        calibration: leader calibration as JSON text ("" if none).
        rates_hz: nominal rates of the streams [Hz], e.g. {"state": 500, "camera/front": 30}.
        software_version: dfmp version that wrote the file.
        extra: anything else (seed, operator...), strings.
    """

    robot: str
    task: str
    episode: int = 0
    control_hz: float = 30.0
    leader: str = ""
    joint_names: tuple[str, ...] = ()
    n_arms: int = 1
    calibration: str = ""
    rates_hz: dict[str, float] = field(default_factory=dict)
    software_version: str = __version__
    extra: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.control_hz <= 0:
            raise RecorderError(f"EpisodeMetadata.control_hz must be > 0, got {self.control_hz}")
        object.__setattr__(self, "joint_names", tuple(self.joint_names))

    def to_record(self) -> dict[str, str]:
        """Flat string map for an MCAP Metadata record (non-strings as JSON)."""
        return {k: v if isinstance(v, str) else json.dumps(v) for k, v in asdict(self).items()}

    @classmethod
    def from_record(cls, d: dict[str, str]) -> EpisodeMetadata:
        kw = {}
        for k in cls.__dataclass_fields__:
            if k not in d:
                continue
            v = d[k]
            kw[k] = v if k in ("robot", "task", "leader", "calibration", "software_version") else json.loads(v)
        kw["joint_names"] = tuple(kw.get("joint_names", ()))
        return cls(**kw)


@dataclass(frozen=True)
class RecordSummary:
    """A closed episode file: its path, messages per topic, and the stamps it spans [ns]."""

    path: Path
    messages: dict[str, int]
    first_ns: int
    last_ns: int

    @property
    def duration_s(self) -> float:
        return max(0, self.last_ns - self.first_ns) / 1e9


class EpisodeRecorder:
    """Writes one episode to ``path``.

    Args:
        path: the ``.mcap`` file to create (must not exist).
        metadata: written as the ``dfmp.episode`` metadata record first thing.
        flush_period_s: close the chunk and flush at least this often (wall time) [s].
        compression: ``zstd``, ``lz4`` or ``none``.
        chunk_size: bytes of messages per chunk before it is closed early.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: EpisodeMetadata,
        flush_period_s: float = 0.5,
        compression: str = "lz4",
        chunk_size: int = 4 * 1024 * 1024,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise RecorderError(f"unknown compression {compression!r}; allowed: {sorted(comp)}")
        if not flush_period_s > 0:
            raise RecorderError(f"flush_period_s must be > 0, got {flush_period_s}")
        self.path = Path(path)
        if self.path.exists():
            raise RecorderError(f"{self.path} exists; episodes are never overwritten")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.metadata = metadata
        self.flush_period_s = flush_period_s
        self._file = open(self.path, "wb")  # noqa: SIM115  (closed in close())
        self._w = Writer(self._file, compression=comp[compression], chunk_size=chunk_size)
        self._w.start(profile=PROFILE, library=f"dfmp {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: Counter[str] = Counter()
        self.first_ns: int | None = None
        self.last_ns = 0
        self._w.add_metadata(META_EPISODE, metadata.to_record())
        self._last_flush = time.monotonic()
        self.flushes = 0
        self.closed = False
        self.flush()

    # ------------------------------------------------------------------ channels
    def _schema(self, stream: Stream) -> int:
        cls = foxglove_schema(stream)
        s = cls.get_schema()
        if s.name not in self._schemas:
            self._schemas[s.name] = self._w.register_schema(s.name, s.encoding, bytes(s.data))
        return self._schemas[s.name]

    def _channel(self, topic: str, stream: Stream, raw: bool, metadata: dict[str, str] | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            if raw:
                cid = self._w.register_channel(topic, RAW_ENCODING, 0, metadata or {})
            else:
                cid = self._w.register_channel(topic, "protobuf", self._schema(stream), metadata or {})
            self._channels[topic] = cid
        return cid

    # ------------------------------------------------------------------ writing
    def write(self, msg: Message, stream: Stream | None = None, log_time_ns: int | None = None) -> None:
        """Record one message on ``stream`` (default by type: see :func:`default_stream`).

        ``log_time_ns`` is the receive time [ns] (default: the message's stamp).
        """
        if self.closed:
            raise RecorderError(f"{self.path} is closed")
        stream = stream or default_stream(msg)
        stamp = msg.stamp_ns
        log_t = stamp if log_time_ns is None else int(log_time_ns)
        if stream is Stream.CAMERA:
            if not isinstance(msg, CameraFrame) or msg.encoding not in ("jpeg", "png"):
                raise RecorderError(f"camera streams take jpeg/png CameraFrames, got {type(msg).__name__}")
            topic = CAMERA_PREFIX + msg.camera
            meta = {"camera": msg.camera, "width": str(msg.width), "height": str(msg.height)}
            cid = self._channel(topic, stream, raw=False, metadata=meta)
            self._w.add_message(cid, log_t, to_foxglove(msg), stamp, sequence=msg.seq & 0xFFFFFFFF)
            self.counts[topic] += 1
        else:
            names = self.metadata.joint_names
            cid = self._channel(stream.value, stream, raw=False)
            self._w.add_message(cid, log_t, to_foxglove(msg, names), stamp)
            rid = self._channel(stream.raw_topic, stream, raw=True)
            self._w.add_message(rid, log_t, encode(msg), stamp)
            self.counts[stream.value] += 1
        if self.first_ns is None:
            self.first_ns = stamp
        self.last_ns = max(self.last_ns, stamp)
        if time.monotonic() - self._last_flush >= self.flush_period_s:
            self.flush()

    def flush(self) -> None:
        """Close the current chunk and hand everything to the OS (survives a process crash)."""
        self._w.flush()
        self._last_flush = time.monotonic()
        self.flushes += 1

    def close(self, outcome: dict[str, str] | None = None) -> RecordSummary:
        """Write the last chunk, then the ``dfmp.episode_end`` record, then the index.

        The end record comes after every message (the chunk in progress is closed first), so a
        file cut anywhere before it has no end record; it counts the messages per topic, which
        readers check against what they read.
        """
        if self.closed:
            raise RecorderError(f"{self.path} is already closed")
        end = {"messages": json.dumps(dict(self.counts)), "first_ns": str(self.first_ns or 0), "last_ns": str(self.last_ns)}
        end.update(outcome or {})
        self._w.flush()  # Writer.add_metadata would put the record before the unfinished chunk
        self._w.add_metadata(META_EPISODE_END, end)
        self._w.finish()
        self._file.close()
        self.closed = True
        return RecordSummary(self.path, dict(self.counts), self.first_ns or 0, self.last_ns)

    def abort(self) -> None:
        """Close the file without finishing it (it will need ``dfmp recover``)."""
        if not self.closed:
            self._file.close()
            self.closed = True


class QueuedRecorder:
    """A bounded queue and a writer thread in front of :class:`EpisodeRecorder`.

    ``submit`` never blocks: when the queue is full the message is dropped and counted in
    :attr:`dropped` (per topic). :attr:`cpu_s` is the writer thread's CPU time [s].
    """

    def __init__(self, recorder: EpisodeRecorder, maxsize: int = 2048) -> None:
        self.recorder = recorder
        self._q: queue.Queue = queue.Queue(maxsize=maxsize)
        self.dropped: Counter[str] = Counter()
        self.cpu_s = 0.0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def submit(self, msg: Message, stream: Stream | None = None, log_time_ns: int | None = None) -> bool:
        try:
            self._q.put_nowait((msg, stream, log_time_ns))
            return True
        except queue.Full:
            s = stream or default_stream(msg)
            self.dropped[CAMERA_PREFIX + msg.camera if s is Stream.CAMERA else s.value] += 1  # type: ignore[union-attr]
            return False

    def _run(self) -> None:
        t0 = time.thread_time()
        while True:
            item = self._q.get()
            if item is None:
                break
            if self.error is None:
                try:
                    self.recorder.write(*item)
                except BaseException as e:  # surfaced by close()
                    self.error = e
            self.cpu_s = time.thread_time() - t0
        self.cpu_s = time.thread_time() - t0

    def close(self, outcome: dict[str, str] | None = None) -> RecordSummary:
        """Drain the queue, stop the thread, close the file."""
        self._q.put(None)
        self._thread.join()
        if self.error is not None:
            self.recorder.abort()
            raise RecorderError(f"recording {self.recorder.path} failed: {self.error}") from self.error
        return self.recorder.close(outcome)


_EPISODE_RE = re.compile(r"episode_(\d{4,})\.mcap$")


class EpisodeFiles:
    """``DIR/episode_NNNN.mcap`` numbering: the next index continues after existing files (resume).

    Holds the folder's writer lock (:class:`dfmp.lock.WriterLock`) until :meth:`close` or the
    process ends: a second collect into the same folder is refused, naming this one.
    """

    def __init__(self, directory: str | Path) -> None:
        from dfmp.lock import WriterLock

        self.dir = Path(directory)
        self._lock = WriterLock(self.dir, "episode folder")
        self.dir.mkdir(parents=True, exist_ok=True)

    def close(self) -> None:
        """Give up the folder's writer lock."""
        self._lock.release()

    def existing(self) -> list[Path]:
        return sorted(p for p in self.dir.glob("episode_*.mcap") if _EPISODE_RE.search(p.name))

    def next_index(self) -> int:
        idx = [int(_EPISODE_RE.search(p.name).group(1)) for p in self.existing()]  # type: ignore[union-attr]
        return max(idx) + 1 if idx else 0

    def path(self, index: int) -> Path:
        return self.dir / f"episode_{index:04d}.mcap"

    def discard(self, path: str | Path) -> None:
        """Delete a discarded episode's file."""
        Path(path).unlink(missing_ok=True)
