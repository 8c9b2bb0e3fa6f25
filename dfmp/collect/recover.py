"""Rebuild a crashed episode file: keep every complete record, write a finished, indexed MCAP.

A writer killed before ``finish()`` leaves no summary or footer, and a half-written last chunk;
``mcap.reader.make_reader`` rejects such a file. Read sequentially, every completed chunk still
yields its schemas, channels and messages (and metadata records sit between chunks); reading
stops at the first incomplete or corrupt record, and everything before it is re-written.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from dfmp.collect.errors import RecorderError
from dfmp.collect.mcap_schemas import META_EPISODE_END


@dataclass(frozen=True)
class RecoverReport:
    """What :func:`recover` kept: messages, metadata records, and why reading stopped."""

    path: Path
    messages: int
    metadata: int
    was_complete: bool
    stopped_because: str


def recover(src: str | Path, dst: str | Path | None = None, compression: str = "lz4") -> RecoverReport:
    """Re-write the readable part of ``src`` as a valid MCAP at ``dst`` (default: replace ``src``).

    Adds a ``dfmp.episode_end`` metadata record with ``recovered = "true"`` when the file had none.
    """
    from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    src = Path(src)
    if not src.is_file():
        raise RecorderError(f"no such file: {src}")
    out = Path(dst) if dst is not None else src
    tmp = out.with_name(out.name + ".recovering")
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    n_msg = n_meta = 0
    complete = False
    reason = "end of file"
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    saw_end = False
    with open(src, "rb") as f, open(tmp, "wb") as g:
        w = Writer(g, compression=comp)
        started = False
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Header):
                    w.start(profile=rec.profile, library=rec.library)
                    started = True
                    continue
                if not started:
                    raise RecorderError(f"{src} does not start with an MCAP header")
                if isinstance(rec, Schema):
                    if rec.id not in schema_ids:
                        schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in channel_ids:
                        channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0), rec.metadata)
                elif isinstance(rec, Message):
                    w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    n_msg += 1
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, rec.metadata)
                    saw_end |= rec.name == META_EPISODE_END
                    n_meta += 1
                elif isinstance(rec, Footer):
                    complete = True
                    reason = "footer (file was complete)"
        except RecorderError:
            g.close()
            tmp.unlink(missing_ok=True)
            raise
        except Exception as e:  # truncated or corrupt tail: keep what came before
            reason = f"{type(e).__name__}: {e}"[:200]
        if not started:
            g.close()
            tmp.unlink(missing_ok=True)
            raise RecorderError(f"{src} holds no MCAP header; nothing to recover")
        if not saw_end:
            w.add_metadata(META_EPISODE_END, {"recovered": "true", "reason": reason})
            n_meta += 1
        w.finish()
    os.replace(tmp, out)
    return RecoverReport(out, n_msg, n_meta, complete, reason)
