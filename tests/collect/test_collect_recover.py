"""`dfmp recover` on damaged files: bad chunks skipped, nothing shrunk, originals kept, complete files untouched;
the end record comes last and its counts are checked (a cut episode never passes as complete)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from dfmp.collect import recover as recover_mod
from dfmp.collect.episode import read_episode
from dfmp.collect.errors import RecorderError
from dfmp.collect.export import ExportConfig, dataset_info, export_episodes
from dfmp.collect.mcap_schemas import Stream
from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder
from dfmp.collect.recover import readable_messages, recover

sys.path.insert(0, str(Path(__file__).parent))
from _collect_fixtures import NAMES, command, state  # noqa: E402

META = EpisodeMetadata(robot="ur5", task="t", joint_names=NAMES)


def _episode(path: Path, batches: int = 6, per: int = 30, extra_state: int = 0, flush_last: bool = True) -> None:
    """``batches`` chunks of ``per`` state + ``per`` command messages (a flush after each batch,
    but the last one unless ``flush_last``)."""
    rec = EpisodeRecorder(path, META, compression="none")
    k = 0
    for _ in range(batches):
        for _ in range(per):
            rec.write(state(k * 2_000_000, np.full(6, 0.001 * k)))
            rec.write(command(k * 2_000_000 + 1, np.full(6, 0.001 * k)))
            k += 1
        if flush_last or k < batches * per:
            rec.flush()
    rec.counts["/state"] += extra_state
    rec.close({"success": "true"})


def _chunk_offsets(path: Path) -> list[int]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return sorted(c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes)


def _state_stamps(path: Path) -> list[int]:
    return [m.stamp_ns for m in read_episode(path, cameras=False).streams.get(Stream.STATE, [])]


def test_a_flipped_byte_costs_one_chunk_not_the_file(tmp_path: Path) -> None:
    path = tmp_path / "episode_0000.mcap"
    _episode(path)
    full = _state_stamps(path)
    offs = _chunk_offsets(path)
    data = bytearray(path.read_bytes())
    # chunk 1's first record claims 2**62 bytes: the chunk does not parse (the file's index is intact)
    body = offs[1] + 9 + 8 + 8 + 8 + 4 + 4 + len("") + 8  # opcode+length, times, size, crc, compression, data length
    data[body + 1 + 7] ^= 0x40
    path.write_bytes(bytes(data))
    floor = readable_messages(path)
    rep = recover(path)
    assert rep.skipped_chunks == 1 and not rep.was_complete
    assert rep.messages >= floor and rep.messages == 4 * 30 * 5  # every other chunk is kept
    assert not path.with_name(path.name + ".orig").exists()  # verified, so the copy went
    ep = read_episode(path, cameras=False)
    assert [m.stamp_ns for m in ep.streams[Stream.STATE]] == full[:30] + full[60:]
    assert ep.partial and "damaged" in ep.incomplete
    assert recover(path).was_complete  # once rebuilt, it is left alone


def test_a_bad_crc_chunk_is_kept_and_marks_the_episode(tmp_path: Path) -> None:
    path = tmp_path / "episode_0000.mcap"
    _episode(path)
    offs = _chunk_offsets(path)
    data = bytearray(path.read_bytes())
    data[offs[1] + 300] ^= 0x01  # inside chunk 1's (uncompressed) messages: parses, CRC wrong
    path.write_bytes(bytes(data))
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        plain = sum(1 for _ in make_reader(f).iter_messages())
    assert plain == 4 * 30 * 6  # a reader that does not check CRCs returns every message (replay does)
    assert readable_messages(path) == 4 * 30  # one that checks them stops at chunk 1
    rep = recover(path)
    assert rep.crc_mismatch_chunks == 1 and rep.messages == plain
    assert read_episode(path, cameras=False).partial


def test_a_complete_file_is_left_untouched(tmp_path: Path) -> None:
    path = tmp_path / "episode_0000.mcap"
    _episode(path)
    before = path.read_bytes()
    ino = path.stat().st_ino
    rep = recover(path)
    assert rep.was_complete and rep.messages == 4 * 30 * 6
    assert path.stat().st_ino == ino and path.read_bytes() == before
    out = tmp_path / "d.zarr"
    cfg = ExportConfig(image_hw=None)
    export_episodes([path], out, cfg)
    recover(path)
    assert export_episodes([path], out, cfg).episodes == 0  # not counted twice
    assert len(dataset_info(out).lengths) == 1


def test_recover_never_keeps_fewer_messages_than_a_reader_gets(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "episode_0000.mcap"
    _episode(path)
    data = path.read_bytes()
    path.write_bytes(data[: _chunk_offsets(path)[-1] + 50])  # crashed inside the last chunk
    before = path.read_bytes()
    real_scan = recover_mod._scan

    def lossy(b: bytes):
        sc = real_scan(b)
        sc.items = sc.items[: len(sc.items) // 2]
        return sc

    monkeypatch.setattr(recover_mod, "_scan", lossy)
    with pytest.raises(RecorderError, match="a reader gets"):
        recover(path)
    assert path.read_bytes() == before and not path.with_name(path.name + ".orig").exists()
    monkeypatch.undo()

    def boom(*a, **k):
        raise KeyboardInterrupt("killed while writing")

    monkeypatch.setattr(recover_mod, "_write", boom)
    with pytest.raises(KeyboardInterrupt):
        recover(path)
    assert path.read_bytes() == before
    monkeypatch.undo()
    path.with_name(path.name + ".orig").write_bytes(before)  # an earlier recovery died after its copy
    with pytest.raises(RecorderError, match="did not finish"):
        recover(path)
    path.with_name(path.name + ".orig").unlink()
    rep = recover(path)
    assert rep.messages == 4 * 30 * 5 and read_episode(path, cameras=False).partial
    with pytest.raises(RecorderError, match="never overwrites"):
        recover(path, tmp_path / "episode_0000.mcap")


def test_the_end_record_comes_after_the_last_chunk(tmp_path: Path) -> None:
    path = tmp_path / "episode_0000.mcap"
    _episode(path, flush_last=False)  # the last chunk is still open when close() is called
    # cut the file where the last chunk starts: the end record must go with it
    path.write_bytes(path.read_bytes()[: _chunk_offsets(path)[-1]])
    recover(path)
    ep = read_episode(path, cameras=False)
    assert len(ep.streams[Stream.STATE]) == 150
    assert ep.partial and ep.end.get("success") != "true"


def test_export_checks_the_end_records_counts(tmp_path: Path) -> None:
    good, cut = tmp_path / "episode_0000.mcap", tmp_path / "episode_0001.mcap"
    _episode(good)
    _episode(cut, extra_state=75)  # the end record counts 75 states the file does not hold
    assert not read_episode(good, cameras=False).partial
    ep = read_episode(cut, cameras=False)
    assert ep.partial and "/state 180/255" in ep.incomplete
    rep = export_episodes([good, cut], tmp_path / "d.zarr", ExportConfig(image_hw=None))
    assert rep.episodes == 1 and rep.skipped_partial == (cut,)
