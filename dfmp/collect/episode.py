"""Reading an episode MCAP back into dfmp messages (the raw wire channels and the camera images)."""

from __future__ import annotations

import json
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from dfmp.collect.errors import RecorderError
from dfmp.collect.mcap_schemas import (
    CAMERA_PREFIX,
    META_EPISODE,
    META_EPISODE_END,
    META_RECOVERY,
    RAW_ENCODING,
    RAW_PREFIX,
    Stream,
    camera_frame_from_foxglove,
)
from dfmp.collect.recorder import EpisodeMetadata
from dfmp.messages import CameraFrame, MessageError, decode


@dataclass
class Episode:
    """One episode file's content.

    Attributes:
        path: the file.
        metadata: its ``dfmp.episode`` record.
        end: its ``dfmp.episode_end`` record ({} if missing).
        streams: stream -> messages in file order (stamps [ns] in each message).
        cameras: camera name -> frames in file order.
        recovery: its ``dfmp.recovery`` record ({} unless ``dfmp recover`` rebuilt it).
        read_counts: messages read per topic (``/state``, ``/camera/front``...), checked against
            the end record's counts.
    """

    path: Path
    metadata: EpisodeMetadata
    end: dict[str, str]
    streams: dict[Stream, list] = field(default_factory=dict)
    cameras: dict[str, list[CameraFrame]] = field(default_factory=dict)
    recovery: dict[str, str] = field(default_factory=dict)
    read_counts: dict[str, int] = field(default_factory=dict)

    @property
    def incomplete(self) -> str:
        """Why the episode is not whole ("" when it is): no end record, recovered, damaged, or
        fewer (or more) messages read than its end record counts."""
        if not self.end:
            return "no end record (the recording was cut)"
        if self.end.get("recovered") == "true":
            return "recovered after a crash (no end record)"
        if int(self.recovery.get("skipped_chunks", 0)) or int(self.recovery.get("crc_mismatch_chunks", 0)):
            return f"damaged: {self.recovery.get('skipped_chunks')} chunk(s) skipped, {self.recovery.get('crc_mismatch_chunks')} with a bad CRC"
        try:
            expected = {k: int(v) for k, v in json.loads(self.end.get("messages", "{}")).items()}
        except (ValueError, TypeError, AttributeError):
            return "its end record's message counts do not parse"
        bad = {t: (self.read_counts.get(t, 0), n) for t, n in expected.items() if self.read_counts.get(t, 0) != n}
        if bad:
            return "messages read/recorded differ: " + ", ".join(f"{t} {a}/{b}" for t, (a, b) in sorted(bad.items()))
        return ""

    @property
    def partial(self) -> bool:
        """True when the recording is not whole (see :attr:`incomplete`)."""
        return bool(self.incomplete)


def read_episode(path: str | Path, cameras: bool = True) -> Episode:
    """Load an episode file (a finished one; run ``dfmp recover`` on a crashed one first)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    p = Path(path)
    try:
        f = open(p, "rb")  # noqa: SIM115
    except OSError as e:
        raise RecorderError(f"cannot open episode {p}: {e}") from None
    with f:
        try:
            reader = make_reader(f)
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            if META_EPISODE not in meta:
                raise RecorderError(f"{p} has no {META_EPISODE} metadata; not a dfmp episode")
            ep = Episode(p, EpisodeMetadata.from_record(meta[META_EPISODE]), meta.get(META_EPISODE_END, {}), recovery=meta.get(META_RECOVERY, {}))
            by_topic = {s.raw_topic: s for s in Stream}
            counts: Counter[str] = Counter()
            for _, ch, msg in reader.iter_messages(log_time_order=False):
                if ch.message_encoding == RAW_ENCODING and ch.topic.startswith(RAW_PREFIX):
                    s = by_topic.get(ch.topic)
                    if s is not None:
                        ep.streams.setdefault(s, []).append(decode(msg.data))
                        counts[s.value] += 1
                elif ch.topic.startswith(CAMERA_PREFIX):
                    counts[ch.topic] += 1
                    if cameras:
                        md = ch.metadata
                        frame = camera_frame_from_foxglove(msg.data, msg.sequence, int(md.get("width", 0)), int(md.get("height", 0)))
                        ep.cameras.setdefault(md.get("camera", ch.topic[len(CAMERA_PREFIX) :]), []).append(frame)
            ep.read_counts = dict(counts)
        except (McapError, MessageError, ValueError, EOFError, RuntimeError, struct.error) as e:  # RuntimeError: lz4
            raise RecorderError(f"cannot read episode {p} ({type(e).__name__}: {e}); if it crashed, run `dfmp recover {p}`") from None
    return ep
