"""Rebuild a crashed or damaged episode file: keep every readable record, write a finished, indexed MCAP.

A writer killed before ``finish()`` leaves no summary or footer, and a half-written last chunk;
``mcap.reader.make_reader`` rejects such a file. :func:`recover` walks the file's top-level
records itself (opcode, length, body), so one bad record costs only that record:

- a chunk whose body does not parse or decompress is skipped, and reading goes on at the next
  record (the length field says where it is; when the length itself is bad, reading resumes at
  the next offset that holds a whole chunk with a matching CRC);
- a chunk that parses but fails its CRC is kept (any MCAP reader would return its messages) and
  counted, so the episode reads as partial;
- reading stops at a record cut by the end of the file.

Safety: a complete file (footer, every chunk's CRC good, an end record) is left untouched; the
rebuilt file must hold at least as many messages as a plain reader gets from the original, or
nothing is replaced; when rebuilding in place the original is kept as ``<file>.orig`` until the
rebuilt file has been read back and verified.

The rebuilt file keeps the original's records in order, adds a ``dfmp.recovery`` metadata record
(what was skipped), and ends with the ``dfmp.episode_end`` record (the original's, or one with
``recovered = "true"`` when the file had none).
"""

from __future__ import annotations

import io
import os
import shutil
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from dfmp.collect.errors import RecorderError
from dfmp.collect.mcap_schemas import META_EPISODE_END, META_RECOVERY

_MAGIC = b"\x89MCAP0\r\n"
_KNOWN_OPCODES = frozenset(range(0x01, 0x10))


@dataclass(frozen=True)
class RecoverReport:
    """What :func:`recover` did.

    Attributes:
        path: the file that now holds the episode (the source itself when it was complete).
        messages: messages kept.
        metadata: metadata records written.
        was_complete: the source was a complete, undamaged file and was left as it is.
        stopped_because: why reading stopped.
        skipped_chunks: chunks that did not parse (their messages are lost).
        crc_mismatch_chunks: chunks kept although their CRC did not match.
        skipped_bytes: bytes of the source that no kept record came from.
    """

    path: Path
    messages: int
    metadata: int
    was_complete: bool
    stopped_because: str
    skipped_chunks: int = 0
    crc_mismatch_chunks: int = 0
    skipped_bytes: int = 0


@dataclass
class _Scan:
    """Everything readable in a file, in file order."""

    profile: str = ""
    library: str = ""
    header: bool = False
    footer: bool = False
    schemas: dict = field(default_factory=dict)  # id -> mcap Schema
    channels: dict = field(default_factory=dict)  # id -> mcap Channel
    items: list = field(default_factory=list)  # mcap Message | Metadata, in file order
    skipped_chunks: int = 0
    crc_mismatch: int = 0
    skipped_bytes: int = 0
    reason: str = "end of file"

    @property
    def damaged(self) -> bool:
        return bool(self.skipped_chunks or self.crc_mismatch or self.skipped_bytes)


def _chunk_records(chunk) -> tuple[list, bool]:
    """(records inside a chunk, CRC ok); raises when the chunk does not decompress or parse."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import get_chunk_data_stream

    stream, n = get_chunk_data_stream(chunk, validate_crc=False)
    data = stream.read(n)
    crc_ok = chunk.uncompressed_crc == 0 or zlib.crc32(data) == chunk.uncompressed_crc
    s = ReadDataStream(io.BytesIO(data))
    out: list = []
    while s.count < n:
        op, length = s.read1(), s.read8()
        if s.count + length > n:
            raise ValueError(f"record of {length} bytes runs past the chunk's end")
        start = s.count
        if op == 0x04:
            out.append(Channel.read(s))
        elif op == 0x05:
            out.append(Message.read(s, length))
        elif op == 0x03:
            out.append(Schema.read(s))
        if s.count - start > length:
            raise ValueError("record body longer than its length")
        s.read(length - (s.count - start))
    return out, crc_ok


def _read_top(data: bytes, i: int):
    """(opcode, record or None, end offset) of the top-level record at ``i``; raises when it does not parse."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema

    op = data[i]
    (length,) = struct.unpack_from("<Q", data, i + 1)
    end = i + 9 + length
    if op not in _KNOWN_OPCODES or end > len(data):
        raise ValueError(f"no record at byte {i}")
    s = ReadDataStream(io.BytesIO(data[i + 9 : end]))
    readers = {0x01: Header.read, 0x02: Footer.read, 0x03: Schema.read, 0x04: Channel.read, 0x06: Chunk.read, 0x0C: Metadata.read}
    if op == 0x05:
        return op, Message.read(s, length), end
    rec = readers[op](s) if op in readers else None
    if s.count > length:
        raise ValueError(f"record at byte {i} longer than its length")
    return op, rec, end


def _resync(data: bytes, i: int) -> int | None:
    """The next offset after ``i`` that holds a whole chunk with a good CRC (or a footer at the right place)."""
    j = i + 1
    while True:
        j = data.find(b"\x06", j)
        if j < 0 or j + 9 > len(data):
            return None
        try:
            op, rec, _ = _read_top(data, j)
            if _chunk_records(rec)[1]:
                return j
        except Exception:  # noqa: BLE001  (not a chunk here: keep looking)
            pass
        j += 1


def _scan(data: bytes) -> _Scan:
    """Walk the top-level records of an MCAP byte string (see the module docstring)."""
    from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema

    sc = _Scan()
    if not data.startswith(_MAGIC):
        sc.reason = "no MCAP magic"
        return sc
    i = len(_MAGIC)
    while i + 9 <= len(data):
        try:
            op, rec, end = _read_top(data, i)
        except Exception as e:  # noqa: BLE001  (a damaged record: find the next good one)
            nxt = _resync(data, i)
            if nxt is None:
                (length,) = struct.unpack_from("<Q", data, i + 1)
                cut = data[i] in _KNOWN_OPCODES and i + 9 + length > len(data)
                sc.reason = f"record at byte {i} cut by the end of the file" if cut else f"unreadable from byte {i} on ({type(e).__name__})"
                sc.skipped_bytes += len(data) - i
                break
            sc.skipped_bytes += nxt - i
            sc.skipped_chunks += 1
            i = nxt
            continue
        if isinstance(rec, Header):
            sc.header, sc.profile, sc.library = True, rec.profile, rec.library
        elif isinstance(rec, Footer):
            sc.footer = True
            sc.reason = "footer"
            break
        elif isinstance(rec, Schema):
            sc.schemas.setdefault(rec.id, rec)
        elif isinstance(rec, Channel):
            sc.channels.setdefault(rec.id, rec)
        elif isinstance(rec, Message | Metadata):
            sc.items.append(rec)
        elif isinstance(rec, Chunk):
            try:
                inner, crc_ok = _chunk_records(rec)
            except Exception:  # noqa: BLE001  (does not decompress or parse: skip the chunk)
                sc.skipped_chunks += 1
                sc.skipped_bytes += end - i
                i = end
                continue
            sc.crc_mismatch += not crc_ok
            for r in inner:
                if isinstance(r, Schema):
                    sc.schemas.setdefault(r.id, r)
                elif isinstance(r, Channel):
                    sc.channels.setdefault(r.id, r)
                else:
                    sc.items.append(r)
        i = end
    else:
        if i < len(data) and not sc.footer:
            sc.reason = f"record at byte {i} cut by the end of the file"
    return sc


def readable_messages(path: str | Path) -> int:
    """Intact messages a plain MCAP reader gets from ``path``: the most that the indexed or the
    sequential reader, both checking CRCs, return before their first error."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader

    counts = []
    with open(path, "rb") as f:
        n = 0
        try:
            for _ in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False):
                n += 1
        except Exception:  # noqa: BLE001  (a reader that fails part-way still returned n)
            pass
        counts.append(n)
        f.seek(0)
        n = 0
        try:
            for r in StreamReader(f, validate_crcs=True).records:
                n += type(r).__name__ == "Message"
        except Exception:  # noqa: BLE001
            pass
        counts.append(n)
    return max(counts)


def _has_end(sc: _Scan) -> bool:
    return any(type(r).__name__ == "Metadata" and r.name == META_EPISODE_END for r in sc.items)


def _write(sc: _Scan, out: Path, comp) -> tuple[int, int]:
    """Write the scanned records to ``out``; returns (messages, metadata records) written."""
    from mcap.writer import Writer

    ends = [r for r in sc.items if type(r).__name__ == "Metadata" and r.name == META_EPISODE_END]
    n_msg = n_meta = 0
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    with open(out, "wb") as g:
        w = Writer(g, compression=comp)
        w.start(profile=sc.profile, library=sc.library)
        for r in sc.items:
            if type(r).__name__ == "Metadata":
                if r.name != META_EPISODE_END:
                    w.flush()  # the chunk in progress goes first: records stay in file order
                    w.add_metadata(r.name, r.metadata)
                    n_meta += 1
                continue
            ch = sc.channels.get(r.channel_id)
            if ch is None:  # its channel record was in a skipped chunk
                continue
            if ch.id not in channel_ids:
                sid = 0
                if ch.schema_id in sc.schemas:
                    if ch.schema_id not in schema_ids:
                        s = sc.schemas[ch.schema_id]
                        schema_ids[ch.schema_id] = w.register_schema(s.name, s.encoding, s.data)
                    sid = schema_ids[ch.schema_id]
                channel_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
            w.add_message(channel_ids[ch.id], r.log_time, r.data, r.publish_time, r.sequence)
            n_msg += 1
        w.flush()
        w.add_metadata(META_RECOVERY, {"reason": sc.reason, "skipped_chunks": str(sc.skipped_chunks),
                                       "crc_mismatch_chunks": str(sc.crc_mismatch), "skipped_bytes": str(sc.skipped_bytes)})
        end = dict(ends[-1].metadata) if ends else {"recovered": "true", "reason": sc.reason}
        w.add_metadata(META_EPISODE_END, end)  # last: a file cut before it has no end record
        w.finish()
    return n_msg, n_meta + 2


def recover(src: str | Path, dst: str | Path | None = None, compression: str = "lz4") -> RecoverReport:
    """Rebuild the readable part of ``src`` as a valid MCAP at ``dst`` (default: in place).

    See the module docstring for what is kept and the safety rules. Raises :class:`RecorderError`
    when the file is not an MCAP, ``dst`` exists, another process writes the folder, or the rebuilt
    file would hold fewer messages than a reader gets from the original.
    """
    from mcap.writer import CompressionType

    from dfmp.lock import WriterLock

    src = Path(src)
    if not src.is_file():
        raise RecorderError(f"no such file: {src}")
    comps = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if compression not in comps:
        raise RecorderError(f"unknown compression {compression!r}; allowed: {sorted(comps)}")
    out = Path(dst) if dst is not None else src
    if dst is not None and out.exists():
        raise RecorderError(f"{out} exists; pass another --out (recover never overwrites a file)")
    with WriterLock(out.parent, "episode folder"):
        data = src.read_bytes()
        sc = _scan(data)
        if not sc.header:
            raise RecorderError(f"{src} holds no MCAP header; nothing to recover")
        if sc.footer and not sc.damaged and _has_end(sc):
            n_msg = sum(type(r).__name__ == "Message" for r in sc.items)
            n_meta = sum(type(r).__name__ == "Metadata" for r in sc.items)
            return RecoverReport(src, n_msg, n_meta, True, "complete file: left as it is")
        floor = readable_messages(src)
        orig = src.with_name(src.name + ".orig")
        tmp = out.with_name(out.name + ".recovering")
        if out == src:
            if orig.exists():
                raise RecorderError(f"{orig} exists (an earlier recovery did not finish); compare it with {src} and remove one")
            shutil.copy2(src, orig)
        try:
            n_msg, n_meta = _write(sc, tmp, comps[compression])
            got = readable_messages(tmp)
            if got != n_msg:
                raise RecorderError(f"rebuilt {src} reads back {got} of {n_msg} messages; original kept")
            if n_msg < floor:
                raise RecorderError(f"rebuilding {src} would keep {n_msg} messages but a reader gets {floor} from it; original kept")
            os.replace(tmp, out)
        except BaseException:
            tmp.unlink(missing_ok=True)
            if out == src:
                orig.unlink(missing_ok=True)  # src was never replaced: the copy is redundant
            raise
        if out == src:
            orig.unlink()  # verified: the original copy may go
    return RecoverReport(out, n_msg, n_meta, False, sc.reason, sc.skipped_chunks, sc.crc_mismatch, sc.skipped_bytes)
