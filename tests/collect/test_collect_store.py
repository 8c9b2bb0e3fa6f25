"""Damaged zarr stores are refused with the reason by `dataset info`, the train reader and export, and export
never deletes committed episodes; one writer per dataset (a second is refused, naming the holder)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dfmp.cli import build_app
from dfmp.collect.errors import ExportError
from dfmp.collect.export import DatasetWriter, dataset_info
from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder
from dfmp.collect.recover import recover
from dfmp.lock import LockError, WriterLock
from dfmp.train.data.replay import DatasetError, load_replay

sys.path.insert(0, str(Path(__file__).parent))
from _collect_fixtures import command, state  # noqa: E402

NAMES = [f"j{i}" for i in range(6)]
ATTRS = {"robot": "ur5", "task": "t", "control_hz": 30.0, "joint_names": NAMES, "n_arms": 1}


def _store(path: Path, lengths=(210, 210, 210), d_a: int = 7) -> Path:
    with DatasetWriter(path, ATTRS) as w:
        for e, n in enumerate(lengths):
            w.append({"action": np.full((n, d_a), e + 1.0, np.float32), "robot_q": np.zeros((n, 6), np.float32),
                      "state": np.full((n, 7), 0.5, np.float32)})
    return path


def _set_ends(path: Path, ends: list[int]) -> None:
    import zarr

    root = zarr.open_group(str(path), mode="a", zarr_format=2)
    del root["meta/episode_ends"]
    root["meta"].create_array("episode_ends", data=np.array(ends, np.int64))


def _all_refuse(path: Path, match: str) -> None:
    """info, the train reader and export all refuse the store with ``match`` in the reason; export changes nothing."""
    before = {p.relative_to(path): p.read_bytes() for p in path.rglob("*") if p.is_file()}
    with pytest.raises(ExportError, match=match):
        dataset_info(path)
    with pytest.raises(DatasetError, match=match):
        load_replay(path)
    with pytest.raises(ExportError, match=match):
        DatasetWriter(path, ATTRS)
    after = {p.relative_to(path): p.read_bytes() for p in path.rglob("*") if p.is_file()}
    assert after == before  # nothing "repaired" away
    r = CliRunner().invoke(build_app(), ["dataset", "info", str(path)])
    assert r.exit_code == 2 and "Traceback" not in r.output and ("damaged" in r.output or "needs" in r.output), r.output


def test_a_deleted_chunk_is_damage_not_zeros(tmp_path: Path) -> None:
    path = _store(tmp_path / "d.zarr")
    assert load_replay(path).data["action"][0, 0] == 1.0
    (path / "data" / "action" / "0.0").unlink()
    _all_refuse(path, r"chunk data/action/0\.0 of a committed episode is missing")


def test_an_all_zero_chunk_is_written(tmp_path: Path) -> None:
    path = _store(tmp_path / "d.zarr")  # robot_q is all zeros (the fill value)
    assert (path / "data" / "robot_q" / "0.0").is_file()
    assert load_replay(path).data["robot_q"].shape == (630, 6)


@pytest.mark.parametrize(("ends", "match"), [([420, 210, 630], "not strictly increasing at entry 1"),
                                              ([210, 420, 5000], "5000 lies past the 630 rows")])
def test_irregular_episode_ends_are_refused(tmp_path: Path, ends: list[int], match: str) -> None:
    path = _store(tmp_path / "d.zarr")
    _set_ends(path, ends)
    _all_refuse(path, match)


def test_a_torn_trailing_end_is_still_read_as_the_committed_episodes(tmp_path: Path) -> None:
    path = _store(tmp_path / "d.zarr")
    _set_ends(path, [210, 420, 630, 0])
    assert load_replay(path).n_episodes == 3 and len(dataset_info(path).lengths) == 3


def test_actions_that_do_not_fit_the_robot_are_refused(tmp_path: Path) -> None:
    path = _store(tmp_path / "d.zarr", d_a=5)  # a 5-D action on a 6-joint, 1-gripper robot
    with pytest.raises(DatasetError, match=r"data/action has shape \(5,\), but robot 'ur5' .* needs \(7,\)"):
        load_replay(path)
    with pytest.raises(ExportError, match="needs"):
        dataset_info(path)


def test_export_refuses_a_folder_that_is_not_a_dataset(tmp_path: Path) -> None:
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("mine")
    with pytest.raises(ExportError, match="not a dfmp dataset"):
        DatasetWriter(tmp_path / "notes", ATTRS)
    assert sorted(p.name for p in (tmp_path / "notes").iterdir()) == ["a.txt"]


HOLDER = textwrap.dedent(
    """
    import sys, time
    from dfmp.collect.export import DatasetWriter
    w = DatasetWriter(sys.argv[1], {"robot": "ur5"})
    print("locked", flush=True)
    time.sleep(60)
    """
)


def test_a_second_writer_is_refused_naming_the_holder_and_a_dead_one_blocks_nobody(tmp_path: Path, child_env: dict) -> None:
    import os
    import signal

    path = tmp_path / "d.zarr"
    env = child_env
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(path)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert p.stdout.readline().strip() == "locked"
        with pytest.raises(LockError, match=rf"dataset {path} is being written by pid {p.pid} \(-c {path}\) since 20"):
            DatasetWriter(path, ATTRS)
        eps = tmp_path / "episodes"
        rec = EpisodeRecorder(eps / "episode_0000.mcap", EpisodeMetadata(robot="ur5", task="t", joint_names=tuple(NAMES)))
        for k in range(30):
            rec.write(state(k * 10_000_000, np.zeros(6)))
            rec.write(command(k * 10_000_000, np.zeros(6)))
        rec.close()
        r = CliRunner().invoke(build_app(), ["dataset", "export", str(eps), "--out", str(path), "--image-size", "none"])
        assert r.exit_code == 2 and f"pid {p.pid}" in r.output and "Traceback" not in r.output, r.output
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    _store(path, lengths=(5,))  # the holder died: its lock went with it
    with WriterLock(tmp_path / "run", "episode folder"), pytest.raises(LockError, match="episode folder"):
        WriterLock(tmp_path / "run", "episode folder")
    shutil.rmtree(path)


HOLD_EPISODES = textwrap.dedent(
    """
    import sys, time
    from dfmp.collect.recorder import EpisodeFiles
    from dfmp.lock import WriterLock
    files = EpisodeFiles(sys.argv[1] + "/episodes")
    run = WriterLock(sys.argv[1] + "/run", "run folder")
    print("locked", flush=True)
    time.sleep(60)
    """
)


def test_collect_and_train_refuse_a_folder_another_process_writes(tmp_path: Path, child_env: dict) -> None:
    import os
    import signal

    from dfmp.train.trainer import TrainConfig, train

    out = tmp_path / "x"
    ds = _store(tmp_path / "d.zarr")
    env = child_env
    p = subprocess.Popen([sys.executable, "-c", HOLD_EPISODES, str(out)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert p.stdout.readline().strip() == "locked"
        r = CliRunner().invoke(build_app(), ["collect", "--sim", "--fast", "--episodes", "1", "--out", str(out), "--cameras", "none"])
        assert r.exit_code == 2 and f"episode folder {out / 'episodes'} is being written by pid {p.pid}" in r.output, r.output
        (out / "episodes" / "episode_0000.mcap").write_bytes(b"\x89MCAP0\r\n")
        with pytest.raises(LockError, match=f"episode folder {out / 'episodes'} is being written by pid {p.pid}"):
            recover(out / "episodes" / "episode_0000.mcap")  # not while a collect writes the folder
        with pytest.raises(LockError, match=f"run folder {out / 'run'} is being written by pid {p.pid}"):
            train(TrainConfig(dataset=str(ds), out=str(out / "run"), policy="flow", preset="tiny", steps=1, progress=False))
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    assert not (out / "run").exists()  # the refused run created nothing
