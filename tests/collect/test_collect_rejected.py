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


def test_nan_commands_injected_during_a_live_collect_never_reach_the_dataset(tmp_path: Path, private_bus) -> None:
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
    rejected = int(ep.end["rejected_commands"])
    assert rejected > 0  # the stray commands reached the robot and were refused
    events = [e for e in ep.streams[Stream.EVENTS] if e.kind.name == "REJECTED"]
    assert len(events) == rejected and all(e.info.startswith("stray: ") for e in events)
    cmds = ep.streams[Stream.COMMAND]
    assert cmds and all(np.isfinite(c.position).all() for c in cmds) and {c.source for c in cmds} <= {"teleop", "stray"}
    root = zarr.open_group(str(tmp_path / "dataset.zarr"), mode="r", zarr_format=2)
    assert np.isfinite(root["data/action"][:]).all()
    info = dataset_info(tmp_path / "dataset.zarr")
    assert info.flagged == ((0, rejected),)
    from typer.testing import CliRunner

    from dfmp.cli import build_app

    r = CliRunner().invoke(build_app(), ["dataset", "info", str(tmp_path / "dataset.zarr")])
    assert r.exit_code == 0 and f"flagged: 1 episode(s) had commands the robot's safety layer rejected (episode (rejections)): 0 ({rejected})" in r.output
    assert json.loads(ep.end["messages"])["/command"] == len(cmds)
