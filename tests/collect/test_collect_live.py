"""Live `dfmp collect` (separate processes over Zenoh, wall clock) and the teleop node's refusal."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from dfmp.collect.session import CollectConfig, run_collect


def test_live_collect_one_short_episode(tmp_path: Path, private_bus) -> None:
    import zarr

    cfg = CollectConfig(robot="ur5", task="pick_place", episodes=1, out=tmp_path, fast=False, cameras=("front",),
                        image_hw=(24, 32), max_seconds=2.0, keep_failures=True)
    rep = run_collect(cfg)
    assert rep.kept == 1
    from dfmp.collect.episode import read_episode
    from dfmp.collect.mcap_schemas import Stream

    ep = read_episode(tmp_path / "episodes" / "episode_0000.mcap")
    # counts and their consistency only: how fast each stream ran on a loaded machine is measured
    # by bench/collect.py (bench_live_collect), not asserted here
    states, cmds, frames = ep.streams[Stream.STATE], ep.streams[Stream.COMMAND], ep.cameras["front"]
    assert len(states) >= 10 and len(cmds) >= 5 and len(ep.streams[Stream.LEADER]) >= 5 and len(frames) >= 2
    counts = json.loads(ep.end["messages"])
    assert counts["/state"] == len(states) and counts["/command"] == len(cmds) and counts["/camera/front"] == len(frames)
    seqs = sorted(f.seq for f in frames)
    assert json.loads(ep.end["frames_lost"]).get("front", 0) == seqs[-1] - seqs[0] + 1 - len(set(seqs))
    assert all(c.source == "teleop" for c in cmds)
    # commands move the follower: the state trajectory is not constant
    q = np.stack([m.position for m in states])
    assert np.ptp(q, axis=0).max() > 0.01
    # the dataset holds the episode resampled on the 30 Hz grid over the span both streams cover
    root = zarr.open_group(str(tmp_path / "dataset.zarr"), mode="r", zarr_format=2)
    n = int(root["meta/episode_ends"][-1])
    ts = root["data/timestamp_ns"][:]
    assert n >= 2 and ts.shape == (n,) and root["data/images_front"].shape[0] == n
    np.testing.assert_allclose(np.diff(ts), 1e9 / 30, atol=1)
    start = max(min(m.stamp_ns for m in states), min(m.stamp_ns for m in cmds), min(f.stamp_ns for f in frames))
    assert ts[0] >= start and ts[-1] <= min(max(m.stamp_ns for m in states), max(m.stamp_ns for m in cmds)) + 2_000_000


def test_teleop_node_refuses_misaligned_leader(private_bus) -> None:
    from dfmp.bus import BusConfig, Node, keys, spawn_process, stop_process
    from dfmp.bus import process as bproc
    from dfmp.collect.nodes import TeleopNodeConfig, control_key, run_teleop_node
    from dfmp.messages import JointCommand, JointState
    from dfmp.robots.lease import LeaseTable, serve_lease

    rid = "teleoptest"
    ready = bproc.event()
    p = spawn_process(run_teleop_node, TeleopNodeConfig(rid, start_active=True), bus=BusConfig.from_env(), ready=ready)
    got: list[JointCommand] = []
    try:
        assert ready.wait(120.0)
        with Node("t", kind="tool", robot_id=rid, config=BusConfig.from_env()) as node:
            node.subscribe(keys.command(rid), JointCommand, got.append)
            serve_lease(node, rid, LeaseTable())  # this test stands for the robot: it grants the lease
            sp, lp = node.publisher(keys.state(rid)), node.publisher(keys.leader(rid))
            names = ("a", "b", "c")
            z = np.zeros(3)
            for _ in range(10):
                sp.put(JointState(time.time_ns(), names, z, z, z, np.zeros(1)))
                time.sleep(0.02)
            def status() -> dict:
                return json.loads(node.get(control_key(rid, "teleop"), b"status")[0])

            k = 0
            while status()["samples"] < 10:  # joint b 1.2 rad away: refused (counted by the node, no sleep-and-hope)
                sp.put(JointState(time.time_ns(), names, z, z, z, np.zeros(1)))  # until the node has a state
                lp.put(JointCommand(time.time_ns(), np.array([0.0, 1.2, 0.0]), np.zeros(1), "leader:t"))
                k += 1
                assert k < 500
                time.sleep(0.02)
            st = status()
            assert st["commands"] == 0 and got == []
            assert st["phase"] == "refused" and "joint1 +1.200 rad" in st["message"]
            for _ in range(10):  # aligned: follows
                lp.put(JointCommand(time.time_ns(), np.array([0.0, 0.005, 0.0]), np.zeros(1), "leader:t"))
                time.sleep(0.02)
            deadline = time.monotonic() + 5
            while not got and time.monotonic() < deadline:
                time.sleep(0.05)
            assert got and got[-1].source == "teleop"
            # a NaN leader sample is dropped and counted; the node keeps following
            n_before = len(got)
            lp.put(JointCommand(time.time_ns(), np.array([0.0, np.nan, 0.0]), np.zeros(1), "leader:t"))
            for _ in range(5):
                lp.put(JointCommand(time.time_ns(), np.array([0.0, 0.01, 0.0]), np.zeros(1), "leader:t"))
                time.sleep(0.02)
            deadline = time.monotonic() + 5
            while len(got) < n_before + 5 and time.monotonic() < deadline:
                time.sleep(0.05)
            status = json.loads(node.get(control_key(rid, "teleop"), b"status")[0])
            assert status["rejected"] == 1 and status["phase"] == "following"
            assert all(np.all(np.isfinite(c.position)) for c in got) and len(got) >= n_before + 5
    finally:
        stop_process(p)


def _home_gello(tmp_path: Path, monkeypatch):
    """A calibrated ur5 Gello config at 1 Mbaud, and emulator ticks holding it at the robot's home."""
    import math

    from dfmp.collect.leaders.gello_config import GelloConfig
    from dfmp.robots.spec import get_robot_spec

    monkeypatch.setenv("DFMP_CONFIG_DIR", str(tmp_path / "cfg"))
    cfg = GelloConfig.load("ur5")
    cfg = GelloConfig(**{**cfg.__dict__, "baud": 1_000_000})
    cfg.save()
    home = get_robot_spec("ur5").q_home
    ticks = {i: int(round(s * q * 2048 / math.pi)) for i, s, q in zip(cfg.ids, cfg.signs, home, strict=True)}
    ticks[cfg.gripper.id] = cfg.gripper.open_ticks
    return cfg, ticks, home


def test_real_robot_path_with_kinematic_driver_gello_and_file_camera(tmp_path: Path, monkeypatch, private_bus) -> None:
    """The non-sim path: dfmp.robots.node driver process + emulated Gello + OpenCV camera process."""
    import cv2
    import pytest

    pytest.importorskip("dynamixel_sdk")
    import zarr

    from dfmp.collect.episode import read_episode
    from dfmp.collect.leaders.dxl_emulator import EmulatorProcess
    from dfmp.collect.mcap_schemas import Stream

    video = tmp_path / "cam.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    for k in range(10):
        vw.write(np.full((48, 64, 3), 20 * k, np.uint8))
    vw.release()
    cfg, ticks, home = _home_gello(tmp_path, monkeypatch)
    with EmulatorProcess(ticks, baud=cfg.baud, emulate_timing=False) as emu:
        c = CollectConfig(robot="ur5", leader="gello", port=emu.port, episodes=1, out=tmp_path / "run", fast=False,
                          sim=False, driver="kinematic", camera_sources=(("front", str(video)),), image_hw=(24, 32), max_seconds=1.5)
        rep = run_collect(c)
    assert rep.kept == 1
    ep = read_episode(tmp_path / "run" / "episodes" / "episode_0000.mcap")
    assert ep.metadata.extra["backend"] == "kinematic"
    # every stream arrived (counts, not rates: rates are bench_live_collect's job)
    assert len(ep.streams[Stream.STATE]) >= 20 and len(ep.streams[Stream.COMMAND]) >= 5
    assert len(ep.streams[Stream.EE_POSE]) >= 2  # pin FK in the robot node
    assert len(ep.cameras["front"]) >= 2
    root = zarr.open_group(str(tmp_path / "run" / "dataset.zarr"), mode="r", zarr_format=2)
    n = int(root["meta/episode_ends"][-1])
    assert root["data/images_front"].shape == (n, 24, 32, 3) and root["data/ee_pose"].shape == (n, 7)


def test_live_collect_with_an_emulated_gello(tmp_path: Path, monkeypatch, private_bus) -> None:
    """Gello servos (emulator process) -> leader node (dynamixel-sdk) -> teleop -> sim, recorded."""
    import pytest

    pytest.importorskip("dynamixel_sdk")
    from dfmp.collect.episode import read_episode
    from dfmp.collect.leaders.dxl_emulator import EmulatorProcess
    from dfmp.collect.leaders.gello_config import GelloConfig
    from dfmp.collect.mcap_schemas import Stream

    cfg, ticks, home = _home_gello(tmp_path, monkeypatch)
    with EmulatorProcess(ticks, baud=cfg.baud, emulate_timing=False) as emu:
        c = CollectConfig(robot="ur5", task="pick_place", leader="gello", port=emu.port, episodes=1, out=tmp_path / "run",
                          fast=False, cameras=(), max_seconds=1.5, keep_failures=True)
        rep = run_collect(c)
    assert rep.kept == 1
    ep = read_episode(tmp_path / "run" / "episodes" / "episode_0000.mcap", cameras=False)
    lead = ep.streams[Stream.LEADER]
    assert len(lead) >= 5 and lead[0].source == "leader:gello"
    np.testing.assert_allclose(lead[-1].position, home, atol=2e-3)  # tick quantisation: pi/2048
    assert len(ep.streams[Stream.COMMAND]) >= 5
    assert GelloConfig.from_dict(json.loads(ep.metadata.calibration)).baud == 1_000_000


def test_the_leader_node_bridges_its_own_gello_and_a_forged_leader_stream_moves_nothing(tmp_path: Path, monkeypatch,
                                                                                      private_bus) -> None:
    """``dfmp collect``'s layout: the teleop bridge runs in the leader node on every reading (one bus hop to the
    robot), so a stray process publishing on the ``leader`` key reaches the recording's leader stream at most,
    never the robot: every command stays on the emulated Gello's pose while forged samples 0.3 rad away flow."""
    import pytest

    pytest.importorskip("dynamixel_sdk")
    from dfmp.bus import BusConfig, Node, keys, spawn_process, stop_process
    from dfmp.bus import process as bproc
    from dfmp.collect.leaders.dxl_emulator import EmulatorProcess
    from dfmp.collect.nodes import LeaderNodeConfig, TeleopNodeConfig, control_key, run_leader_node
    from dfmp.messages import JointCommand, JointState
    from dfmp.robots.lease import LeaseTable, serve_lease
    from dfmp.robots.spec import get_robot_spec

    cfg, ticks, home = _home_gello(tmp_path, monkeypatch)
    rid, names = "ur5", get_robot_spec("ur5").joint_names
    got: list[JointCommand] = []
    with EmulatorProcess(ticks, baud=cfg.baud, emulate_timing=False) as emu:
        ready = bproc.event()
        config = LeaderNodeConfig(rid, "gello", {"config": "ur5", "port": emu.port}, 100.0,
                                  teleop=TeleopNodeConfig(rid, start_active=True))
        p = spawn_process(run_leader_node, config, bus=BusConfig.from_env(), ready=ready)
        try:
            assert ready.wait(120.0)
            with Node("t", kind="tool", robot_id=rid, config=BusConfig.from_env()) as node:
                node.subscribe(keys.command(rid), JointCommand, got.append)
                serve_lease(node, rid, LeaseTable())  # this test stands for the robot: state and lease
                sp, forged = node.publisher(keys.state(rid)), node.publisher(keys.leader(rid))
                z = np.zeros(len(home))

                def status() -> dict:
                    return json.loads(node.get(control_key(rid, "teleop"), b"status")[0])

                deadline = time.monotonic() + 60
                while len(got) < 10:  # aligned at home: the bridge follows the Gello
                    sp.put(JointState(time.time_ns(), names, home, z, z, np.zeros(1)))
                    assert time.monotonic() < deadline, f"no commands from the leader node: {status()}"
                    time.sleep(0.02)
                assert {c.source for c in got} == {"teleop"}
                before, samples = len(got), status()["samples"]
                for _ in range(30):
                    sp.put(JointState(time.time_ns(), names, home, z, z, np.zeros(1)))
                    forged.put(JointCommand(time.time_ns(), home + 0.3, np.zeros(1), "leader:gello"))
                    time.sleep(0.02)
                while len(got) < before + 20:  # the bridge goes on with the Gello's own readings
                    sp.put(JointState(time.time_ns(), names, home, z, z, np.zeros(1)))
                    assert time.monotonic() < deadline + 60, f"the bridge stopped: {status()}"
                    time.sleep(0.02)
                assert status()["samples"] > samples
        finally:
            stop_process(p)
    positions = np.array([c.position for c in got])
    np.testing.assert_allclose(positions, np.tile(home, (len(got), 1)), atol=2e-3)  # tick quantisation: pi/2048


def test_control_queries_turn_handler_failures_and_bad_replies_into_collect_errors(private_bus) -> None:
    import pytest

    from dfmp.bus import BusConfig, Node
    from dfmp.collect.errors import CollectError
    from dfmp.collect.live import ask as _ask
    from dfmp.collect.nodes import control_key

    rid = "asktest"

    def broken(_p: bytes) -> bytes:
        raise CollectError("sim reset timed out")

    with Node("served", kind="tool", robot_id=rid, config=BusConfig.from_env()) as server, \
            Node("asker", kind="tool", robot_id=rid, config=BusConfig.from_env()) as node:
        server.queryable(control_key(rid, "ok"), lambda _p: b'{"q": [1.0]}')
        server.queryable(control_key(rid, "broken"), broken)
        server.queryable(control_key(rid, "garbage"), lambda _p: b"\xff not json")
        server.queryable(control_key(rid, "list"), lambda _p: b"[1, 2]")
        assert _ask(node, control_key(rid, "ok")) == {"q": [1.0]}
        with pytest.raises(CollectError, match="broken.*sim reset timed out"):
            _ask(node, control_key(rid, "broken"))
        with pytest.raises(CollectError, match="not JSON"):
            _ask(node, control_key(rid, "garbage"))
        with pytest.raises(CollectError, match="JSON object"):
            _ask(node, control_key(rid, "list"))
        with pytest.raises(CollectError, match="no answer"):
            _ask(node, control_key(rid, "nobody"), timeout_s=0.3)


def test_driver_options_ask_the_driver_registry() -> None:
    import pytest

    from dfmp.collect.nodes import driver_options
    from dfmp.errors import DfmpError

    assert driver_options("kinematic", "panda", {}) == {"robot": "panda"}
    assert driver_options("kinematic", "panda", {"robot": "ur5"}) == {"robot": "ur5"}  # an explicit choice wins
    assert driver_options("ur5", "ur5", {"host": "10.0.0.2"}) == {"host": "10.0.0.2"}  # takes a spec, not a name
    with pytest.raises(DfmpError, match="unknown driver 'nope'"):
        driver_options("nope", "ur5", {})


def test_rate_divider_fires_at_the_mean_rate_even_when_counts_are_skipped():
    from dfmp.rate import RateDivider

    every = RateDivider(30.0, 500.0)
    fired = [k for k in range(1, 5001) if every.due(k)]
    assert len(fired) == 1 + 300  # the first cycle, then 10 s at 30 Hz exactly (not 500 / 17 = 29.4 Hz)
    assert set(np.diff(fired)) == {16, 17}
    skipping = RateDivider(30.0, 500.0)
    assert sum(skipping.due(k) for k in range(3, 5002, 3)) == 1 + 300  # catch-up cycles skip counts (k = 3 .. 5001)
    assert not any(RateDivider(0.0, 500.0).due(k) for k in range(100))


def test_the_sim_node_serves_reset_status_objects_cameras_and_episode_events(private_bus) -> None:
    """dfmp.sim.node (the one sim robot node of collect and deploy): counts and events, no rates."""
    from dfmp.bus import BusConfig, Node, keys, spawn_process, stop_process
    from dfmp.bus import process as bproc
    from dfmp.bus.selftest import wait_for
    from dfmp.collect.live import process_plan
    from dfmp.messages import CameraFrame, EndEffectorPose, EpisodeEvent, EpisodeEventKind, JointState
    from dfmp.sim.node import SimNodeConfig, run_sim_node, sim_key

    rid = "simnodetest"
    assert process_plan(CollectConfig(robot="ur5", fast=False), 30.0)[0].target is run_sim_node
    cfg = SimNodeConfig(rid, "ur5", "avoid", seed=0, cameras=("front", "wrist"), image_hw=(24, 32), camera_hz=30.0,
                        objects_hz=0.0, ee_pose_hz=30.0)
    got: dict[str, list] = {"state": [], "objects": [], "front": [], "wrist": [], "ee": [], "events": []}
    with Node("t", kind="tool", robot_id=rid, config=BusConfig.from_env(), handle_signals=False) as node:
        node.subscribe(keys.state(rid), JointState, got["state"].append)
        node.subscribe(keys.objects(rid), JointState, got["objects"].append)
        node.subscribe(keys.camera(rid, "front"), CameraFrame, got["front"].append)
        node.subscribe(keys.camera(rid, "wrist"), CameraFrame, got["wrist"].append)
        node.subscribe(keys.ee_pose(rid), EndEffectorPose, got["ee"].append)
        node.subscribe(keys.episode_events(rid), EpisodeEvent, got["events"].append)
        ready = bproc.event()
        p = spawn_process(run_sim_node, cfg, bus=BusConfig.from_env(), ready=ready)
        try:
            assert ready.wait(120.0)
            # a second robot node for the same robot id is refused (one line, exit 2) and the first keeps serving
            second_ready = bproc.event()
            second = spawn_process(run_sim_node, cfg, bus=BusConfig.from_env(), ready=second_ready)
            second.join(120.0)
            assert second.exitcode == 2 and not second_ready.is_set() and p.is_alive()
            assert wait_for(lambda: len(got["front"]) >= 3 and len(got["wrist"]) >= 3 and len(got["ee"]) >= 3, 30.0)
            f = got["front"][-1]
            assert (f.width, f.height) == (32, 24) and f.to_rgb().shape == (24, 32, 3)
            # objects go out with every state, stamped like it (what a state+objects checkpoint needs); both are
            # best effort (congestion control DROP), so on a loaded machine the subscriber may lose one of a pair:
            # nearly every object must still have its state (a fresh-clone run at load 4 on 2 cores lost some)
            stamps = {s.stamp_ns for s in got["state"]}
            first = got["objects"][:50]
            assert len(first) >= 10 and sum(o.stamp_ns in stamps for o in first) >= 0.9 * len(first)
            assert got["objects"][-1].names == ("goal_x", "goal_y", "goal_z")
            reply = json.loads(node.get(sim_key(rid, "reset"), json.dumps({"seed": 7}).encode(), timeout_s=15.0)[0])
            assert reply["seed"] == 7 and len(reply["q"]) == 6
            assert wait_for(lambda: any(e.kind is EpisodeEventKind.START and e.info == "seed=7" for e in got["events"]), 10.0)
            st = json.loads(node.get(sim_key(rid, "status"), timeout_s=5.0)[0])
            assert st["seed"] == 7 and st["success"] is False and st["cycles"] > 0
            n_cycles = st["cycles"]
            assert len(got["front"]) <= n_cycles * 30 / 500 + 2  # rendered at camera_hz of the physics rate
        finally:
            stop_process(p)


def test_collect_with_an_emulated_gello_from_the_cli(tmp_path: Path, monkeypatch, private_bus) -> None:
    """`dfmp collect --leader gello --emulate`: the documented way to try the live pipeline without hardware."""
    import pytest

    pytest.importorskip("dynamixel_sdk")
    from typer.testing import CliRunner

    from dfmp.cli import build_app
    from dfmp.collect.episode import read_episode
    from dfmp.collect.mcap_schemas import Stream
    from dfmp.robots.spec import get_robot_spec

    monkeypatch.setenv("DFMP_CONFIG_DIR", str(tmp_path / "cfg"))  # the shipped ur5 Gello config, no user calibration
    args = ["collect", "--robot", "ur5", "--sim", "--leader", "gello", "--emulate", "--episodes", "1", "--max-seconds", "1.5",
            "--cameras", "none", "--keep-failures", "--out", str(tmp_path / "try")]
    r = CliRunner().invoke(build_app(), args)
    assert r.exit_code == 0, r.output
    ep = read_episode(tmp_path / "try" / "episodes" / "episode_0000.mcap", cameras=False)
    lead = ep.streams[Stream.LEADER]
    assert len(lead) >= 5 and lead[0].source == "leader:gello"
    np.testing.assert_allclose(lead[-1].position, get_robot_spec("ur5").q_home, atol=2e-3)  # held at home
    r = CliRunner().invoke(build_app(), [*args[:5], "scripted", *args[6:]])
    assert r.exit_code == 2 and "--emulate emulates a serial leader" in r.output


def test_the_sim_node_announces_success_once_the_task_settled(private_bus) -> None:
    """Driven cycle by cycle in this process by the task's expert (no wall clock): SUCCESS goes out once, after
    the task stayed achieved for the settle time, as a lock-step rollout would end."""
    from dfmp.bus import BusConfig, Node, keys
    from dfmp.bus.selftest import wait_for
    from dfmp.clock import SimClock
    from dfmp.messages import EpisodeEvent, EpisodeEventKind
    from dfmp.sim.node import SimNode, SimNodeConfig

    rid = "simsuccess"
    events: list[EpisodeEvent] = []
    with Node("watch", kind="tool", robot_id=rid, config=BusConfig.from_env(), handle_signals=False) as watch, \
            Node("sim", kind="robot", robot_id=rid, config=BusConfig.from_env(), handle_signals=False) as node:
        watch.subscribe(keys.episode_events(rid), EpisodeEvent, events.append)
        clock = SimClock(time.time_ns())  # starts now (stamps line up with the bus), then moves 2 ms a cycle
        sim = SimNode(SimNodeConfig(rid, "ur5", "avoid", seed=3), node, clock=clock)
        try:
            with sim.driver:
                expert = sim.task.expert(np.random.default_rng([3, 1]))
                settled_at = achieved = None
                for k in range(150 * 500 // 30):
                    if k % 16 == 0:  # ~30 Hz, like a leader
                        q, g = expert.act(sim.task.observation(), k / 500)
                        sim.driver.command(np.asarray(q), np.atleast_1d(g), "test")
                    sim.cycle()
                    clock.advance_ns(2_000_000)  # one 500 Hz driver period
                    if settled_at is None and sim.status()["settled"]:
                        settled_at = k
                    if achieved is None and sim.task.success():
                        achieved = k
                assert settled_at is not None and achieved is not None, sim.status()
                # settled only after the task stayed achieved ~10 checks at 30 Hz (167 physics cycles)
                assert settled_at - achieved >= 150, (achieved, settled_at)
        finally:
            sim.close()
        assert wait_for(lambda: any(e.kind is EpisodeEventKind.SUCCESS for e in events), 10.0)
        assert [e.info for e in events if e.kind is EpisodeEventKind.SUCCESS] == ["seed=3"]  # once
