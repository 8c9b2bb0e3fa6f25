"""Reading an episode MCAP back into dfmp messages: each stream's protobuf channel, decoded through the
schema in the file (the standard ``mcap_protobuf`` decoder); a format-1 file's ``/raw`` channels."""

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
    Stream,
    decode_record,
    is_legacy_channel,
    stream_of_topic,
)
from dfmp.collect.recorder import EpisodeMetadata
from dfmp.messages import CameraFrame, MessageError, decode


class _NoSummary:
    channels: dict = {}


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
    from google.protobuf.message import DecodeError
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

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
            counts: Counter[str] = Counter()
            legacy = any(is_legacy_channel(c.message_encoding, c.topic) for c in (reader.get_summary() or _NoSummary()).channels.values())
            raw_streams = {s.raw_topic: s for s in Stream}
            decoders = DecoderFactory()
            for schema, ch, msg in reader.iter_messages(log_time_order=False):
                if legacy and not ch.topic.startswith(CAMERA_PREFIX):  # format 1: the /raw channels hold the data
                    s = raw_streams.get(ch.topic) if is_legacy_channel(ch.message_encoding, ch.topic) else None
                    if s is not None:
                        ep.streams.setdefault(s, []).append(decode(msg.data))
                        counts[s.value] += 1
                    continue
                s = stream_of_topic(ch.topic)
                if s is None:
                    continue
                counts[ch.topic] += 1
                if s is Stream.CAMERA and not cameras:
                    continue
                dec = decoders.decoder_for(ch.message_encoding, schema)
                if dec is None:
                    raise RecorderError(f"{p}: channel {ch.topic} ({ch.message_encoding}) has no protobuf schema")
                m = decode_record(s, dec(msg.data), dict(ch.metadata), msg.sequence)
                if s is Stream.CAMERA:
                    ep.cameras.setdefault(ch.metadata.get("camera", ch.topic[len(CAMERA_PREFIX) :]), []).append(m)
                else:
                    ep.streams.setdefault(s, []).append(m)
            ep.read_counts = dict(counts)
        except (McapError, MessageError, DecodeError, ValueError, EOFError, RuntimeError, struct.error) as e:  # RuntimeError: lz4
            raise RecorderError(f"cannot read episode {p} ({type(e).__name__}: {e}); if it crashed, run `dfmp recover {p}`") from None
    return ep
