"""MCAP episodes -> zarr (format 2) Diffusion Policy layout: resampling, keys, atomic commit."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from dfmp.collect.episode import read_episode
from dfmp.collect.errors import ExportError
from dfmp.collect.export import (
    DatasetWriter,
    ExportConfig,
    dataset_info,
    episode_arrays,
    export_episodes,
    plot_dataset,
)
from dfmp.collect.mcap_schemas import Stream
from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder
from dfmp.messages import JointState

sys.path.insert(0, str(Path(__file__).parent))
from _collect_fixtures import NAMES, command, ee, frame, state  # noqa: E402

S = 1_000_000_000


def _episode(path: Path, seconds: float = 1.0, phase: float = 0.0, crash: bool = False) -> None:
    """Record a synthetic episode; ``crash``: flush what was written, then die before ``close()``."""
    rec = EpisodeRecorder(path, EpisodeMetadata(robot="ur5", task="pick_place", joint_names=NAMES))
    t0 = 5 * S
    for k in range(int(seconds * 500)):  # state at 500 Hz: q_j = t [s] + j
        t = t0 + k * 2_000_000
        ts = (t - t0) / S
        rec.write(state(t, ts + np.arange(6) + phase, g=ts))
        if k % 5 == 0:  # commands at 100 Hz, stamped 1 ms after the state
            rec.write(command(t + 1_000_000, ts + 0.5 + np.arange(6), g=1.0))
            rec.write(ee(t, ts))
            rec.write(JointState(t, ("cube_x", "cube_y"), [ts, -ts], [0, 0], [0, 0]), Stream.OBJECTS)
        if k % 17 == 0:  # ~30 fps camera
            rec.write(frame(t, k // 17))
    if crash:
        rec.flush()
        rec.abort()
    else:
        rec.close()


def test_resampling_holds_the_latest_sample(tmp_path: Path) -> None:
    _episode(tmp_path / "e.mcap")
    a = episode_arrays(read_episode(tmp_path / "e.mcap"), ExportConfig(control_hz=30.0, image_hw=(24, 32), hold_tolerance_s=0.0))
    n = a["action"].shape[0]
    assert 28 <= n <= 30
    t = (a["timestamp_ns"] - 5 * S) / S
    np.testing.assert_allclose(np.diff(a["timestamp_ns"]), S / 30, atol=1)
    # latest 500 Hz state at or before each tick: floor to 2 ms
    held = np.floor(t * 500 + 1e-9) / 500
    np.testing.assert_allclose(a["robot_q"][:, 0], held, atol=1e-6)
    np.testing.assert_allclose(a["state"][:, 6], held, atol=1e-6)  # gripper
    np.testing.assert_allclose(a["state"][:, 7:], np.stack([np.floor(t * 100 + 1e-9) / 100, -np.floor(t * 100 + 1e-9) / 100], 1), atol=1e-6)
    # commands at 100 Hz stamped +1 ms: never one from the future
    cmd_t = a["action"][:, 0] - 0.5
    assert np.all(cmd_t <= t + 1e-6) and np.all(t - cmd_t < 0.0101 + 1e-6)
    assert a["action"].shape == (n, 7) and a["action"][0, 6] == 1.0
    assert a["ee_pose"].shape == (n, 7)
    assert a["images_front"].shape == (n, 24, 32, 3) and a["images_front"].dtype == np.uint8
    assert a["state"].dtype == np.float32 and a["timestamp_ns"].dtype == np.int64


def test_export_layout_readable_as_zarr2(tmp_path: Path) -> None:
    paths = [tmp_path / f"episode_{i:04d}.mcap" for i in range(3)]
    for i, p in enumerate(paths):
        _episode(p, seconds=0.5 + 0.25 * i, phase=i)
    out = tmp_path / "dataset.zarr"
    rep = export_episodes(paths[:2], out, ExportConfig(image_hw=(24, 32)))
    assert rep.episodes == 2
    export_episodes(paths[2:], out, ExportConfig(image_hw=(24, 32)))  # resume: appended
    # zarr format 2 on disk: .zgroup/.zarray JSON, no zarr.json
    assert json.loads((out / ".zgroup").read_text())["zarr_format"] == 2
    assert json.loads((out / "data" / "action" / ".zarray").read_text())["zarr_format"] == 2
    assert not (out / "zarr.json").exists()
    info = dataset_info(out)
    assert len(info.lengths) == 3 and np.all(np.diff(info.lengths) > 0) and info.lengths.sum() == info.keys["action"][0]
    assert info.attrs["format_version"] == 1 and info.attrs["robot"] == "ur5" and info.attrs["control_hz"] == 30
    assert info.attrs["action_space"] == "joint" and "state" in info.attrs["obs_keys"] and "images_front" in info.attrs["obs_keys"]
    assert info.keys["action"][1:] == (7,)
    assert info.action_max[0] > info.action_min[0]
    png = plot_dataset(out, tmp_path / "p.png")
    assert png.stat().st_size > 1000
    with pytest.raises(ExportError, match="robot"):
        DatasetWriter(out, {"robot": "panda"})


def test_bimanual_action_is_per_arm() -> None:
    from dfmp.collect.export import join_per_arm

    q = np.arange(14, dtype=float)[None]
    g = np.array([[100.0, 200.0]])
    assert join_per_arm(q, g)[0].tolist() == [*range(7), 100.0, *range(7, 14), 200.0]
    assert join_per_arm(q[:, :6], g[:, :1])[0].tolist() == [*range(6), 100.0]
    with pytest.raises(ExportError, match="equally"):
        join_per_arm(q[:, :13], g)


KILLED_BEFORE_COMMIT = """
import os, signal, sys
import numpy as np
from dfmp.collect.export import DatasetWriter
DatasetWriter._commit = lambda self, end: os.kill(os.getpid(), signal.SIGKILL)  # the process dies right there
w = DatasetWriter(sys.argv[1], {"robot": "ur5", "task": "t"})
w.append({"action": np.full((10, 3), 2.0, np.float32), "state": np.zeros((10, 2), np.float32)})
"""


def test_crash_mid_append_never_shows_half_an_episode(tmp_path: Path, monkeypatch, child_env: dict) -> None:
    import subprocess

    import zarr

    out = tmp_path / "d.zarr"
    ep = {"action": np.ones((10, 3), np.float32), "state": np.zeros((10, 2), np.float32)}
    w = DatasetWriter(out, {"robot": "ur5", "task": "t"})
    w.append(ep)

    def interrupted(self, end: int) -> None:
        raise KeyboardInterrupt("Ctrl-C just before the commit")

    monkeypatch.setattr(DatasetWriter, "_commit", interrupted)
    with pytest.raises(KeyboardInterrupt):
        w.append({k: v * 2 for k, v in ep.items()})
    monkeypatch.undo()
    assert w.data["action"].shape == (10, 3)  # rolled back in-process
    w.close()
    # a process SIGKILLed just before the commit cannot roll back: its rows stay on disk, uncommitted
    env = child_env
    p = subprocess.run([sys.executable, "-c", KILLED_BEFORE_COMMIT, str(out)], env=env, capture_output=True, text=True)
    assert p.returncode == -9, p.stderr
    raw = zarr.open_group(str(out), mode="r", zarr_format=2)
    assert raw["data/action"].shape == (20, 3) and raw["meta/episode_ends"][:].tolist() == [10]
    info = dataset_info(out)
    assert info.lengths.tolist() == [10] and info.keys["action"] == (10, 3)
    assert float(info.action_max.max()) == 1.0  # the half-written episode is invisible
    w2 = DatasetWriter(out, {"robot": "ur5", "task": "t"})  # reopen repairs the tail
    assert w2.repaired.rows_dropped == 10
    w2.append({k: v * 3 for k, v in ep.items()})
    import zarr

    root = zarr.open_group(str(out), mode="r", zarr_format=2)
    assert root["meta/episode_ends"][:].tolist() == [10, 20]
    assert root["data/action"].shape == (20, 3)
    assert root["data/action"][10:].max() == 3.0
    with pytest.raises(ExportError, match="differ"):
        w2.append({"action": np.ones((5, 3), np.float32)})
    with pytest.raises(ExportError, match="'state'"):  # checked before any row is written
        w2.append({"action": np.ones((5, 3), np.float32), "state": np.ones((5, 4), np.float32)})
    assert root["data/action"].shape == (20, 3)


def test_torn_commit_keeps_every_committed_episode(tmp_path: Path) -> None:
    """zarr's append resizes the metadata before it writes the chunk: a crash between the two
    leaves ``episode_ends[-1]`` at the fill value 0, which must not truncate the dataset."""
    import zarr

    out = tmp_path / "d.zarr"
    w = DatasetWriter(out, {"robot": "ur5", "task": "t"})
    for n, v in ((5, 1.0), (4, 2.0)):
        w.append({"action": np.full((n, 3), v, np.float32)})

    # the process dies inside the third append's commit: its rows and provenance are written, the
    # commit's metadata resize lands, its chunk does not
    w.data["action"].append(np.full((6, 3), 3.0, np.float32), axis=0)
    w.root.attrs["episode_sources"] = [*w.sources, {"name": "torn.mcap", "sha256": "0" * 64}]
    w.episode_ends.resize((w.n_episodes + 1,))
    w.close()
    root = zarr.open_group(str(out), mode="r", zarr_format=2)
    assert root["meta/episode_ends"][:].tolist() == [5, 9, 0]  # the torn state on disk
    info = dataset_info(out)  # readers see only the committed episodes
    assert info.lengths.tolist() == [5, 4] and info.keys["action"] == (9, 3)
    w2 = DatasetWriter(out, {"robot": "ur5", "task": "t"})
    assert w2.repaired.ends_dropped == 1 and w2.repaired.rows_dropped == 6
    root = zarr.open_group(str(out), mode="r", zarr_format=2)
    assert root["meta/episode_ends"][:].tolist() == [5, 9] and root["data/action"].shape == (9, 3)
    np.testing.assert_array_equal(root["data/action"][:, 0], [1.0] * 5 + [2.0] * 4)
    assert len(w2.sources) == 2  # the torn episode's provenance entry is gone too
    w2.append({"action": np.full((2, 3), 4.0, np.float32)})
    assert zarr.open_group(str(out), mode="r", zarr_format=2)["meta/episode_ends"][:].tolist() == [5, 9, 11]
    with pytest.raises(ExportError, match="at least one row"):
        w2.append({"action": np.zeros((0, 3), np.float32)})
    w2.close()
    # an end past the rows present (rows lost, end kept) is damage, not a torn commit: refused, nothing dropped
    zarr.open_group(str(out), mode="a", zarr_format=2)["meta/episode_ends"].append(np.array([50], np.int64))
    with pytest.raises(ExportError, match="past the 11 rows"):
        DatasetWriter(out, {"robot": "ur5"})
    assert zarr.open_group(str(out), mode="r", zarr_format=2)["meta/episode_ends"][:].tolist() == [5, 9, 11, 50]


def test_export_skips_partial_episodes_unless_asked(tmp_path: Path) -> None:
    from dfmp.collect.recover import recover

    good, crashed = tmp_path / "episode_0000.mcap", tmp_path / "episode_0001.mcap"
    _episode(good, seconds=0.5)
    _episode(crashed, seconds=0.6, crash=True)  # killed mid-episode: no end record
    assert recover(crashed).messages > 0  # readable again, marked recovered
    assert read_episode(crashed).partial and not read_episode(good).partial
    cfg = ExportConfig(image_hw=None)
    rep = export_episodes([good, crashed], tmp_path / "d.zarr", cfg)
    assert rep.episodes == 1 and rep.skipped_partial == (crashed,)
    assert len(dataset_info(tmp_path / "d.zarr").lengths) == 1
    rep = export_episodes([good, crashed], tmp_path / "d.zarr", cfg, include_partial=True)
    assert rep.episodes == 1 and rep.skipped_exported == (good,) and rep.skipped_partial == ()
    assert len(dataset_info(tmp_path / "d.zarr").lengths) == 2


def test_export_rerun_after_a_failure_adds_no_duplicates(tmp_path: Path) -> None:
    from dfmp.collect.errors import RecorderError

    paths = [tmp_path / f"episode_{i:04d}.mcap" for i in range(3)]
    for i, p in enumerate(paths):
        _episode(p, seconds=0.4 + 0.1 * i, phase=i)
    bad = paths[1].read_bytes()
    paths[1].write_bytes(bad[:200])  # unreadable: the export fails midway
    out = tmp_path / "d.zarr"
    cfg = ExportConfig(image_hw=None)
    with pytest.raises(RecorderError):
        export_episodes(paths, out, cfg)
    assert len(dataset_info(out).lengths) == 1
    paths[1].write_bytes(bad)  # fixed; run the same export again
    rep = export_episodes(paths, out, cfg)
    assert rep.episodes == 2 and rep.skipped_exported == (paths[0],)
    info = dataset_info(out)
    assert len(info.lengths) == 3 and np.all(np.diff(info.lengths) > 0)
    assert [s["name"] for s in info.attrs["episode_sources"]] == [p.name for p in paths]
    assert export_episodes(paths, out, cfg).episodes == 0  # a third run adds nothing
    # a different file under a known name is new content: exported
    paths[0].unlink()
    _episode(paths[0], seconds=0.3, phase=5)
    assert export_episodes(paths[:1], out, cfg).episodes == 1


def test_a_failed_first_episode_leaves_no_keys_behind(tmp_path: Path, monkeypatch) -> None:
    w = DatasetWriter(tmp_path / "d.zarr", {"robot": "ur5"})

    def fail(self, end: int) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(DatasetWriter, "_commit", fail)
    with pytest.raises(OSError):
        w.append({"action": np.ones((3, 2), np.float32), "state": np.ones((3, 1), np.float32)})
    monkeypatch.undo()
    assert w.n_episodes == 0 and all(a.shape[0] == 0 for _, a in w.data.arrays())
    w.append({"action": np.ones((4, 2), np.float32)})  # a different key set is fine for the real first episode
    info = dataset_info(tmp_path / "d.zarr")
    assert sorted(info.keys) == ["action"] and info.lengths.tolist() == [4] and info.attrs["episode_sources"] == [None]
