"""Recorder -> MCAP (one protobuf channel per stream, schemas in the file), read back, crash + recover;
format-1 files (Foxglove + /raw dfmp channels) stay readable."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from dfmp.collect.episode import read_episode
from dfmp.collect.errors import RecorderError
from dfmp.collect.mcap_schemas import Stream
from dfmp.collect.recorder import EpisodeFiles, EpisodeMetadata, EpisodeRecorder, QueuedRecorder
from dfmp.collect.recover import recover
from dfmp.messages import EpisodeEvent, EpisodeEventKind

sys.path.insert(0, str(Path(__file__).parent))
from _collect_fixtures import NAMES, command, ee, frame, state  # noqa: E402

META = EpisodeMetadata(robot="ur5", task="pick_place", episode=3, leader="scripted", joint_names=NAMES, calibration='{"offsets": [0]}', rates_hz={"state": 500.0})


def _write_episode(path: Path, n: int = 40) -> list:
    rec = EpisodeRecorder(path, META)
    sent = []
    for k in range(n):
        t = 1_000_000_000 + k * 10_000_000
        q = np.full(6, 0.01 * k)
        msgs = [(state(t, q, 0.1), None), (command(t + 1, q + 0.1, 0.2), None), (command(t + 2, q + 0.2, 0.3, "leader:scripted"), Stream.LEADER), (ee(t, k * 0.001), None)]
        if k % 3 == 0:
            msgs.append((frame(t, k // 3), None))
        for m, s in msgs:
            rec.write(m, s)
            sent.append(m)
    rec.write(EpisodeEvent(2_000_000_000, EpisodeEventKind.KEEP, 3, "success"))
    summary = rec.close({"success": "true"})
    assert summary.messages["/state"] == n and summary.messages["/camera/front"] == (n + 2) // 3
    return sent


def test_episode_round_trip_and_foxglove_schemas(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path = tmp_path / "episode_0003.mcap"
    sent = _write_episode(path)
    ep = read_episode(path)
    assert ep.metadata == META
    assert ep.end["success"] == "true"
    st = ep.streams[Stream.STATE]
    np.testing.assert_array_equal([m.position for m in st], [m.position for m in sent if type(m).__name__ == "JointState"])
    assert [m.source for m in ep.streams[Stream.LEADER]] == ["leader:scripted"] * 40
    frames = ep.cameras["front"]
    src_frames = [m for m in sent if type(m).__name__ == "CameraFrame"]
    assert [(f.stamp_ns, f.seq, f.data, f.width, f.height) for f in frames] == [(f.stamp_ns, f.seq, f.data, f.width, f.height) for f in src_frames]
    assert frames[0].to_rgb().shape == (48, 64, 3)
    with open(path, "rb") as f:
        r = make_reader(f)
        summ = r.get_summary()
        schemas = {s.name for s in summ.schemas.values()}
        assert schemas == {"foxglove.JointStates", "foxglove.CompressedImage", "foxglove.PosesInFrame", "dfmp.JointCommand", "dfmp.EpisodeEvent"}
        topics = {c.topic: c.message_encoding for c in summ.channels.values()}
        assert topics == dict.fromkeys(["/state", "/command", "/leader", "/ee_pose", "/events", "/camera/front"], "protobuf")  # each stream once
    with pytest.raises(RecorderError, match="stream /state takes JointState"):
        EpisodeRecorder(tmp_path / "x.mcap", META).write(command(1, np.zeros(6)), Stream.STATE)
    with pytest.raises(RecorderError, match="never overwritten"):
        EpisodeRecorder(path, META)


def test_every_channel_decodes_with_the_plain_mcap_reader(tmp_path: Path) -> None:
    """What any MCAP tool does: the protobuf decoder factory and the schema in the file, nothing of dfmp."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path = tmp_path / "episode_0003.mcap"
    _write_episode(path)
    seen: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, _, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            assert schema is not None and schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            seen.setdefault(channel.topic, []).append(decoded)
    assert sorted(seen) == ["/camera/front", "/command", "/ee_pose", "/events", "/leader", "/state"]
    st = seen["/state"][5]
    assert [j.name for j in st.joints] == [*NAMES, "gripper0"] and st.joints[0].position == pytest.approx(0.05)
    assert st.timestamp.seconds == 1 and st.timestamp.nanos == 50_000_000
    cmd = seen["/leader"][0]
    assert cmd.source == "leader:scripted" and list(cmd.position) == pytest.approx([0.2] * 6) and list(cmd.gripper) == [0.3]
    assert seen["/events"][0].kind_name == "KEEP" and seen["/events"][0].info == "success"
    assert seen["/camera/front"][0].format == "jpeg" and seen["/camera/front"][0].data[:2] == b"\xff\xd8"
    assert seen["/ee_pose"][1].poses[0].position.x == pytest.approx(0.001)


def test_format_1_files_stay_readable(tmp_path: Path) -> None:
    """A file as dfmp wrote it before: Foxglove channels for viewers, the data in /raw dfmp channels."""
    import foxglove.messages as fm
    from mcap.writer import Writer

    from dfmp.messages import encode

    path = tmp_path / "old.mcap"
    sent = [state(1_000_000_000 + k, np.full(6, 0.1 * k), 0.5) for k in range(5)]
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="dfmp", library="dfmp 0.1")
        w.add_metadata("dfmp.episode", META.to_record())
        s = fm.JointStates.get_schema()
        viewer = w.register_channel("/state", "protobuf", w.register_schema(s.name, s.encoding, bytes(s.data)))
        raw = w.register_channel("/raw/state", "dfmp", 0)
        for m in sent:
            w.add_message(viewer, m.stamp_ns, fm.JointStates(joints=[]).encode(), m.stamp_ns)
            w.add_message(raw, m.stamp_ns, encode(m), m.stamp_ns)
        w.add_metadata("dfmp.episode_end", {"messages": '{"/state": 5}', "success": "true"})
        w.finish()
    ep = read_episode(path)
    assert [m.stamp_ns for m in ep.streams[Stream.STATE]] == [m.stamp_ns for m in sent] and not ep.partial
    np.testing.assert_array_equal(ep.streams[Stream.STATE][4].position, sent[4].position)


def test_queued_recorder_drops_when_full_and_counts(tmp_path: Path) -> None:
    q = QueuedRecorder(EpisodeRecorder(tmp_path / "e.mcap", META), maxsize=1)
    for k in range(500):
        q.submit(state(k, np.zeros(6)))
    s = q.close()
    assert s.messages["/state"] + q.dropped["/state"] == 500
    assert q.cpu_s > 0


def test_episode_files_resume(tmp_path: Path) -> None:
    files = EpisodeFiles(tmp_path)
    assert files.next_index() == 0
    files.path(0).write_bytes(b"")
    files.path(7).write_bytes(b"")
    assert files.next_index() == 8
    files.discard(files.path(7))
    assert files.next_index() == 1


CHILD = textwrap.dedent(
    """
    import sys, time, numpy as np
    sys.path.insert(0, {here!r})
    from _collect_fixtures import state, frame, NAMES
    from dfmp.collect.recorder import EpisodeRecorder, EpisodeMetadata
    rec = EpisodeRecorder({path!r}, EpisodeMetadata(robot="ur5", task="t", joint_names=NAMES), flush_period_s=1e9)
    k = 0
    while True:
        for _ in range(50):
            rec.write(state(k, np.full(6, float(k))))
            k += 1
        rec.write(frame(k, k // 50))
        rec.flush()
        print(k, flush=True)
        time.sleep(0.01)
    """
)


def test_sigkill_mid_episode_then_recover(tmp_path: Path, child_env: dict) -> None:
    path = tmp_path / "episode_0000.mcap"
    code = CHILD.format(here=str(Path(__file__).parent), path=str(path))
    env = child_env
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
    flushed = 0
    try:
        for _ in range(6):
            line = p.stdout.readline()
            assert line, "recorder child died"
            flushed = int(line)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    from mcap.reader import make_reader

    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017  (crashed file: no summary/footer)
        list(make_reader(f).iter_messages())
    with pytest.raises(RecorderError, match="recover"):
        read_episode(path)
    report = recover(path)
    assert not report.was_complete
    ep = read_episode(path)
    st = ep.streams[Stream.STATE]
    # every message up to the last flush the child reported, in order, and only whole batches
    assert len(st) >= flushed and len(st) % 50 == 0
    np.testing.assert_array_equal([m.stamp_ns for m in st], np.arange(len(st)))
    assert len(ep.cameras["front"]) == len(st) // 50
    assert ep.end["recovered"] == "true"
    # a complete file recovers to itself
    again = recover(path, tmp_path / "copy.mcap")
    assert again.was_complete and again.messages == report.messages
