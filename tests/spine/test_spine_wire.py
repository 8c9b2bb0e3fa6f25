"""docs/wire.md is the wire contract: it is what `python -m dfmp.wire` renders, its fixed headers are the
encoders' struct formats, and a decoder written from the document alone decodes real messages."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dfmp.messages import (
    FIXED_TYPES,
    IMAGE_ENCODINGS,
    MESSAGE_TYPES,
    ActionChunk,
    CameraFrame,
    EndEffectorPose,
    EpisodeEvent,
    EpisodeEventKind,
    JointCommand,
    JointState,
    encode,
)
from dfmp.wire import render

DOC = Path(__file__).resolve().parents[2] / "docs" / "wire.md"


def test_document_is_the_rendered_contract():
    assert DOC.read_text() == render(), "docs/wire.md is stale: run `python -m dfmp.wire > docs/wire.md`"


def parse_doc(text: str) -> dict[int, list[tuple[str, str]]]:
    """Type id -> [(field, type)] from the '### Name (type N)' tables of the document."""
    out: dict[int, list[tuple[str, str]]] = {}
    for m in re.finditer(r"^### (\w+) \(type (\d+)\)\n(.*?)(?=^##|\Z)", text, re.S | re.M):
        rows = re.findall(r"^\| (\w+) \| `([^`]+)` \|", m.group(3), re.M)
        out[int(m.group(2))] = rows
    return out


def test_fixed_headers_are_the_encoders_struct_formats():
    doc = parse_doc(DOC.read_text())
    assert sorted(doc) == sorted(int(t) for t in MESSAGE_TYPES)
    for typ, cls in MESSAGE_TYPES.items():
        fixed = []
        for _, t in doc[int(typ)]:
            if t not in FIXED_TYPES:
                break
            fixed.append(FIXED_TYPES[t])
        assert "<" + "".join(fixed) == cls._H.format, cls.__name__


def decode_from_doc(payload: bytes, doc: dict[int, list[tuple[str, str]]]) -> tuple[int, dict]:
    """A decoder that knows only what docs/wire.md says."""
    magic, version, typ = struct.unpack_from("<2sBB", payload, 0)
    assert magic == b"DF" and version == 1
    pos, out = 4, {}

    def take(n: int) -> bytes:
        nonlocal pos
        assert pos + n <= len(payload)
        pos += n
        return payload[pos - n:pos]

    def count(expr: str) -> int:
        return int(eval(expr, {}, dict(out)))  # e.g. "n", "7*k", "T*D" over earlier fields

    for name, t in doc[typ]:
        if t in FIXED_TYPES:
            (out[name],) = struct.unpack("<" + FIXED_TYPES[t], take(struct.calcsize("<" + FIXED_TYPES[t])))
        elif m := re.fullmatch(r"(f64|f32)\[(.+)\]", t):
            dt = np.dtype("<f8" if m.group(1) == "f64" else "<f4")
            n = count(m.group(2))
            out[name] = np.frombuffer(take(n * dt.itemsize), dt)
        elif m := re.fullmatch(r"utf8\[u16\](?:\*(\w+))?", t):
            k = count(m.group(1)) if m.group(1) else 1
            strs = [take(struct.unpack("<H", take(2))[0]).decode() for _ in range(k)]
            out[name] = tuple(strs) if m.group(1) else strs[0]
        elif t == "bytes[u32]":
            out[name] = take(struct.unpack("<I", take(4))[0])
        elif t == "names[u32]":
            raw = take(struct.unpack("<I", take(4))[0]).decode()
            out[name] = tuple(raw.split("\x00")) if raw else ()
        else:
            raise AssertionError(f"the document uses a type it does not define: {t}")
    assert pos == len(payload), "the document's layout leaves trailing bytes"
    return typ, out


def same(msg, fields: dict) -> None:
    for name, value in fields.items():
        if not hasattr(msg, name):
            continue  # a count
        want = getattr(msg, name)
        if name == "encoding":
            want = IMAGE_ENCODINGS.index(want)
        if isinstance(want, np.ndarray):
            np.testing.assert_array_equal(np.asarray(value).reshape(want.shape), want)
        else:
            assert (int(want) if isinstance(want, int) else want) == value, name


floats = st.floats(allow_nan=False, width=64)
names = st.text(st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)), min_size=1, max_size=8)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(0, 7), g=st.integers(0, 2), stamp=st.integers(-2**63, 2**63 - 1), data=st.data())
def test_a_decoder_written_from_the_document_reads_every_message(n, g, stamp, data):
    doc = parse_doc(DOC.read_text())
    vec = lambda k, f=floats: np.array(data.draw(st.lists(f, min_size=k, max_size=k)))  # noqa: E731
    t, d = data.draw(st.integers(1, 4)), data.draw(st.integers(1, 9))
    msgs = [
        JointState(stamp, tuple(data.draw(st.lists(names, min_size=n, max_size=n))), vec(n), vec(n), vec(n), vec(g)),
        JointCommand(stamp, vec(n), vec(g), data.draw(names)),
        EndEffectorPose(stamp, tuple(f"f{i}" for i in range(g)), vec(7 * g).reshape(g, 7)),
        CameraFrame(stamp, data.draw(names), 2, 1, "rgb8", bytes(range(6)), seq=data.draw(st.integers(0, 2**32 - 1))),
        CameraFrame(stamp, "front", 640, 480, "jpeg", data.draw(st.binary(max_size=64))),
        ActionChunk(stamp, data.draw(st.integers(1, 2**62)), vec(t * d, st.floats(allow_nan=False, width=32)).reshape(t, d),
                    start_offset=data.draw(st.integers(-2**31, 2**31 - 1)), seq=7),
        EpisodeEvent(stamp, EpisodeEventKind.KEEP, data.draw(st.integers(-1, 2**31 - 1)), data.draw(names)),
    ]
    for msg in msgs:
        typ, fields = decode_from_doc(encode(msg), doc)
        assert typ == int(msg.TYPE)
        same(msg, fields)
