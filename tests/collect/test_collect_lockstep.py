"""`dfmp collect --fast` (scripted leader, lock-step sim) -> MCAP + zarr; `dfmp replay` reproduces it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dfmp.cli import build_app

runner = CliRunner()


def test_fast_collect_then_replay(tmp_path: Path) -> None:
    import zarr

    out = tmp_path / "run"
    args = ["collect", "--robot", "ur5", "--sim", "--task", "pick_place", "--leader", "scripted", "--episodes", "2",
            "--out", str(out), "--fast", "--cameras", "front", "--image-size", "24x32", "--max-seconds", "1.0", "--keep-failures"]
    r = runner.invoke(build_app(), args)
    assert r.exit_code == 0, r.output
    eps = sorted((out / "episodes").glob("episode_*.mcap"))
    assert [p.name for p in eps] == ["episode_0000.mcap", "episode_0001.mcap"]
    root = zarr.open_group(str(out / "dataset.zarr"), mode="r", zarr_format=2)
    ends = root["meta/episode_ends"][:]
    assert ends.tolist() == [30, 60]  # 1 s at 30 Hz, one row per control tick
    assert root["data/images_front"].shape == (60, 24, 32, 3)
    assert root["data/state"].shape == (60, 6 + 1 + 7)
    # the action row k is the command sent at tick k; the state row k+1 moved toward it
    act, q = root["data/action"][:30], root["data/robot_q"][:30]
    assert np.abs(act[:-1, :6] - q[:-1]).max() < 0.5
    # refusing to overwrite, then resuming
    r = runner.invoke(build_app(), args)
    assert r.exit_code == 2 and "--resume" in r.output
    r = runner.invoke(build_app(), [*args[:9], "1", *args[10:], "--resume"])
    assert r.exit_code == 0, r.output
    assert zarr.open_group(str(out / "dataset.zarr"), mode="r")["meta/episode_ends"][:].tolist() == [30, 60, 90]
    # the session recorded where each episode came from: exporting its episodes again adds nothing
    r = runner.invoke(build_app(), ["dataset", "export", str(out / "episodes"), "--out", str(out / "dataset.zarr"), "--image-size", "24x32"])
    assert r.exit_code == 0 and "skipped 3 file(s) already in the dataset" in r.output and "+0 episodes" in r.output, r.output
    # replay: same commands through the safety layer reproduce the recorded joints
    r = runner.invoke(build_app(), ["replay", str(eps[1]), "--robot", "ur5", "--sim"])
    assert r.exit_code == 0, r.output
    err = float(r.output.split("max joint error ")[1].split(" rad")[0])
    assert err < 1e-3
    r = runner.invoke(build_app(), ["replay", str(eps[1]), "--robot", "panda", "--sim"])
    assert r.exit_code == 2 and "recorded on 'ur5'" in r.output


def test_collect_refuses_bad_options(tmp_path: Path) -> None:
    r = runner.invoke(build_app(), ["collect", "--sim", "--leader", "gello", "--fast", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "scripted" in r.output
    r = runner.invoke(build_app(), ["collect", "--sim", "--fast", "--image-size", "big", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "HxW" in r.output


@pytest.mark.parametrize("layout", [("block_xyz", "block_quat_wxyz")])
def test_object_names(layout) -> None:
    from dfmp.sim.tasks.base import object_names

    class T:
        obs_dim = 6 + 1 + 7
        state_layout = ("q", "gripper", *layout)

        class robot:  # noqa: N801
            n_joints = 6
            n_arms = 1

    assert object_names(T()) == ("block_x", "block_y", "block_z", "block_quat_w", "block_quat_x", "block_quat_y", "block_quat_z")


def test_replay_on_a_robot_node(tmp_path: Path, private_bus) -> None:
    out = tmp_path / "run"
    r = runner.invoke(build_app(), ["collect", "--sim", "--fast", "--episodes", "1", "--out", str(out), "--cameras", "none",
                                    "--max-seconds", "1.0", "--keep-failures"])
    assert r.exit_code == 0, r.output
    ep = out / "episodes" / "episode_0000.mcap"
    r = runner.invoke(build_app(), ["replay", str(ep), "--real", "--driver", "kinematic"])
    assert r.exit_code == 0, r.output
    assert "replayed 30 commands" in r.output
    assert float(r.output.split("max joint error ")[1].split(" rad")[0]) < 0.3
    from dfmp.collect.episode import read_episode
    from dfmp.collect.errors import CollectError
    from dfmp.collect.replay_robot import replay_on_robot
    from dfmp.robots.spec import get_robot_spec

    q0 = get_robot_spec("ur5").q_home.copy()
    q0[2] += 1.0
    with pytest.raises(CollectError, match=r"too far .* \+?-?1\.000 rad"):
        replay_on_robot(read_episode(ep, cameras=False), "kinematic", {"q0": q0})


@pytest.mark.parametrize(
    ("field", "value", "says"),
    [("leader_hz", 0.0, "leader_hz must be a finite number > 0, got 0.0"), ("leader_hz", float("nan"), "leader_hz"),
     ("reset_s", -1.0, "reset_s must be a finite number >= 0, got -1.0"), ("max_seconds", -2.0, "max_seconds"),
     ("max_seconds", float("inf"), "max_seconds"), ("control_hz", -30.0, "control_hz"), ("image_hw", (0, 96), "image_hw")],
)
def test_collect_config_names_the_bad_value(field: str, value, says: str) -> None:
    from dfmp.collect.errors import CollectError
    from dfmp.collect.session import CollectConfig

    with pytest.raises(CollectError, match=says.replace("(", r"\(").replace(")", r"\)")):
        CollectConfig(**{field: value})
    CollectConfig(max_seconds=0.0, reset_s=0.0)  # the documented "use the default" values are fine


def test_task_object_state_is_the_tail_of_the_observed_state() -> None:
    from dfmp.sim.tasks import make_task

    task = make_task("pick_place", robot="ur5", cameras=(), image_size=(24, 32))
    try:
        obs = task.reset(3)
        n = task.robot.n_joints + task.robot.n_arms
        np.testing.assert_array_equal(task.object_state(), obs["state"][n:])
        assert task.object_state().shape == (task.obs_dim - n,)
    finally:
        task.close()


def test_a_resume_that_does_not_fit_fails_before_recording(tmp_path: Path) -> None:
    out = tmp_path / "run"
    base = ["collect", "--sim", "--fast", "--episodes", "1", "--out", str(out), "--max-seconds", "0.5", "--keep-failures", "--cameras", "front"]
    assert runner.invoke(build_app(), [*base, "--image-size", "24x32"]).exit_code == 0
    for change in (["--image-size", "16x16"], ["--cameras", "side", "--image-size", "24x32"]):
        r = runner.invoke(build_app(), [*base, *change, "--resume"])
        assert r.exit_code == 2 and "holds images of front 24x32; this collect would record" in r.output, r.output
        assert sorted(p.name for p in (out / "episodes").iterdir()) == ["episode_0000.mcap"]  # nothing recorded
    r = runner.invoke(build_app(), ["dataset", "export", str(out / "episodes"), "--out", str(out / "dataset.zarr"), "--image-size", "24x32"])
    assert r.exit_code == 0 and "+0 episodes" in r.output, r.output  # later exports still work


def test_an_episode_the_dataset_refuses_is_moved_aside_and_named(tmp_path: Path) -> None:
    import numpy as np

    from dfmp.collect.export import DatasetWriter

    out = tmp_path / "run"
    attrs = {"robot": "ur5", "task": "pick_place", "control_hz": 30.0}
    with DatasetWriter(out / "dataset.zarr", attrs) as w:  # a store whose episodes hold only an action
        w.append({"action": np.ones((4, 7), np.float32)})
    r = runner.invoke(build_app(), ["collect", "--sim", "--fast", "--episodes", "1", "--out", str(out), "--max-seconds", "0.5",
                                    "--keep-failures", "--cameras", "none", "--resume"])
    assert r.exit_code == 2 and "episode_0000.mcap.rejected: the dataset refused it (episode keys" in r.output, r.output
    assert [p.name for p in (out / "episodes").iterdir()] == ["episode_0000.mcap.rejected"]
    r = runner.invoke(build_app(), ["dataset", "info", str(out / "dataset.zarr")])
    assert r.exit_code == 0 and "episodes: 1" in r.output


def test_a_failed_take_moves_on_to_the_next_seed_and_an_operator_discard_retries_it(tmp_path) -> None:
    """A scripted expert is deterministic: retrying the seed it failed on fails until the attempt limit (a
    cup_stack demo collect spent its whole attempt budget on one seed). Failed takes advance the seed; an
    operator's discard of a good take re-records the same scene."""
    import pytest

    from dfmp.collect.config import CollectConfig
    from dfmp.collect.errors import CollectError
    from dfmp.collect.loop import Session, Take, run_episodes

    session = Session.open(CollectConfig(episodes=2, out=tmp_path / "out", fast=True, cameras=()), ("j",), 1, ())
    seeds: list[int] = []

    def record(idx: int, seed: int, path) -> Take:
        seeds.append(seed)
        if len(seeds) == 2:
            return Take(success=True, keep=False)  # the operator discards a good take
        return Take(success=False, keep=False)  # the task judged it failed (not kept without --keep-failures)

    try:
        with pytest.raises(CollectError, match="gave up after 16 attempts"):
            run_episodes(session, record)
    finally:
        session.close()
    assert seeds[:5] == [0, 1, 1, 2, 3] and seeds[-1] == 14
