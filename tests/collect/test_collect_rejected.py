"""What is recorded is what was commanded: the safety layer's verdict, never a rejected command as data."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

from dfmp.collect.session import CollectConfig, run_collect


def test_judged_command_is_the_passed_target_or_a_rejection() -> None:
    from dfmp.messages import EpisodeEvent, EpisodeEventKind, JointCommand
    from dfmp.robots.node import judged_command
    from dfmp.robots.safety import SafetyLayer
    from dfmp.robots.spec import get_robot_spec

    spec = get_robot_spec("ur5")
    layer = SafetyLayer(spec)
    q = spec.q_home.copy()
    from dfmp.robots.safety import Command

    ok = JointCommand(5, q, np.array([0.5]), "teleop")
    v = layer.filter(10, Command(q, np.array([0.5]), 10, "teleop"))
    out = judged_command(ok, v)
    assert isinstance(out, JointCommand) and out.stamp_ns == 5 and out.source == "teleop"
    np.testing.assert_allclose(out.position, v.q_target)
    nan = np.full(spec.n_joints, np.nan)
    v = layer.filter(20, Command(nan, np.array([0.5]), 20, "stray"))
    out = judged_command(JointCommand(7, nan, np.array([0.5]), "stray"), v)
    assert isinstance(out, EpisodeEvent) and out.kind is EpisodeEventKind.REJECTED and out.info.startswith("stray: ")
    assert judged_command(ok, layer.filter(30, None)) is None  # no fresh command judged


def test_nan_commands_from_a_stray_process_during_a_live_collect_never_reach_the_dataset(tmp_path: Path, private_bus) -> None:
    """A stray process publishing NaN targets on the robot's command key holds no lease: the robot node drops
    its commands before they reach the safety layer, so nothing of it is recorded and the data stays finite."""
    import zarr

    from dfmp.bus import BusConfig, Node, keys
    from dfmp.collect.episode import read_episode
    from dfmp.collect.export import dataset_info
    from dfmp.collect.mcap_schemas import Stream
    from dfmp.messages import JointCommand

    stop = threading.Event()
    sent = [0]

    def stray() -> None:  # another process on the robot's command key, sending NaN targets
        with Node("stray", kind="tool", robot_id="ur5", config=BusConfig.from_env()) as node:
            pub = node.publisher(keys.command("ur5"))
            while not stop.is_set():
                pub.put(JointCommand(time.time_ns(), np.full(6, np.nan), np.array([0.0]), "stray"))
                sent[0] += 1
                stop.wait(0.02)

    t = threading.Thread(target=stray, daemon=True)
    t.start()
    try:
        cfg = CollectConfig(robot="ur5", task="pick_place", episodes=1, out=tmp_path, fast=False, cameras=(),
                            max_seconds=3.0, keep_failures=True)
        rep = run_collect(cfg)
    finally:
        stop.set()
        t.join()
    assert rep.kept == 1 and sent[0] > 0
    ep = read_episode(tmp_path / "episodes" / "episode_0000.mcap", cameras=False)
    cmds = ep.streams[Stream.COMMAND]
    assert cmds and all(np.isfinite(c.position).all() for c in cmds) and {c.source for c in cmds} == {"teleop"}
    assert int(ep.end["rejected_commands"]) == 0  # dropped by the lease, never judged
    root = zarr.open_group(str(tmp_path / "dataset.zarr"), mode="r", zarr_format=2)
    assert np.isfinite(root["data/action"][:]).all()
    assert dataset_info(tmp_path / "dataset.zarr").flagged == ()
    assert json.loads(ep.end["messages"])["/command"] == len(cmds)


def test_an_episode_with_rejected_commands_is_flagged_and_holds_no_rejected_target(tmp_path: Path) -> None:
    """What the recorder gets from a robot node: applied commands, and rejections as REJECTED events. Export
    writes only the applied targets and flags the episode; `dataset info` names it."""
    import sys

    import zarr
    from typer.testing import CliRunner

    from dfmp.cli import build_app
    from dfmp.collect.export import ExportConfig, dataset_info, export_episodes
    from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder
    from dfmp.messages import EpisodeEvent, EpisodeEventKind

    sys.path.insert(0, str(Path(__file__).parent))
    from _collect_fixtures import NAMES, command, state

    path = tmp_path / "episodes" / "episode_0000.mcap"
    path.parent.mkdir()
    rec = EpisodeRecorder(path, EpisodeMetadata(robot="ur5", task="pick_place", joint_names=NAMES))
    t0, rejected = 5_000_000_000, 0
    for k in range(500):  # 1 s of state at 500 Hz, commands at 100 Hz, every 7th of them refused
        t = t0 + k * 2_000_000
        rec.write(state(t, np.full(6, k / 500)))
        if k % 5 == 0:
            if (k // 5) % 7 == 3:
                rec.write(EpisodeEvent(t, EpisodeEventKind.REJECTED, -1, "stray: non-finite target"))
                rejected += 1
            else:
                rec.write(command(t, np.full(6, k / 500)))
    rec.close({"success": "true"})
    export_episodes([path], tmp_path / "dataset.zarr", ExportConfig(control_hz=30.0, image_hw=None))
    assert np.isfinite(zarr.open_group(str(tmp_path / "dataset.zarr"), mode="r", zarr_format=2)["data/action"][:]).all()
    assert rejected > 0 and dataset_info(tmp_path / "dataset.zarr").flagged == ((0, rejected),)
    r = CliRunner().invoke(build_app(), ["dataset", "info", str(tmp_path / "dataset.zarr")])
    assert r.exit_code == 0 and f"(episode (rejections)): 0 ({rejected})" in r.output, r.output
