"""The live view: a Foxglove WebSocket client connected to `dfmp view` receives a joint state and a camera
frame while a live sim collect runs; the component converts every viewed message and drops bad ones."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from dfmp.collect.mcap_schemas import message_class
from dfmp.collect.view_client import first_messages, read_view_port
from dfmp.messages import ActionChunk, CameraFrame, EpisodeEvent, EpisodeEventKind, JointState, encode


def test_live_view_component_forwards_each_stream_and_drops_malformed(tmp_path):
    import foxglove
    from mcap.reader import make_reader

    from dfmp.collect.view import LiveView, chunk_json

    ctx = foxglove.Context()
    view = LiveView("arm1", ctx)
    st = JointState(5, ("a", "b"), np.array([0.1, 0.2]), np.zeros(2), np.zeros(2), np.array([0.5]))
    assert view.on_payload("dfmp/arm1/state", encode(st)) is None  # no sink watches /state yet
    assert view.on_payload("dfmp/arm1/state", b"garbage") is None  # nor decoded: not counted malformed
    assert view.counters == {"unwatched": 2, "malformed": 0}
    writer = foxglove.open_mcap(tmp_path / "view.mcap", context=ctx)  # a sink on every channel
    assert view.on_payload("dfmp/arm1/state", encode(st)) == "/state"
    cam = CameraFrame(6, "front", 2, 1, "jpeg", b"\xff\xd8jpeg", 3)
    assert view.on_payload("dfmp/arm1/camera/front", encode(cam)) == "/camera/front"
    raw = CameraFrame(6, "side", 2, 1, "rgb8", bytes(range(6)), 4)
    assert view.on_payload("dfmp/arm1/camera/side", encode(raw)) == "/camera/side"
    chunk = ActionChunk(7, 33_333_333, np.arange(6, dtype=np.float32).reshape(3, 2), start_offset=1)
    assert view.on_payload("dfmp/arm1/policy/chunk", encode(chunk)) == "/policy/chunk"
    rejected = EpisodeEvent(8, EpisodeEventKind.REJECTED, 0, "controller: NaN in the target")
    assert view.on_payload("dfmp/arm1/command/rejected", encode(rejected)) == "/safety/rejected"
    assert view.on_payload("dfmp/arm2/state", encode(st)) is None  # another robot's namespace
    assert view.on_payload("dfmp/arm1/state", b"garbage") is None
    view.on_status("/controller/status", b"{not json", 8)
    view.on_status("/controller/status", json.dumps({"status": "hold"}).encode(), 9)
    view.on_status("/safety/status", json.dumps({"estop": False}).encode(), 9)
    writer.close()
    assert view.counters == {"/state": 1, "/camera/front": 1, "/camera/side": 1, "/policy/chunk": 1, "/safety/rejected": 1,
                             "/controller/status": 1, "/safety/status": 1, "malformed": 2, "unwatched": 2}

    with open(tmp_path / "view.mcap", "rb") as f:  # what a sink got: the recorder's schemas, the bus's bytes
        logged = {ch.topic: (sch.name, msg.data) for sch, ch, msg in make_reader(f).iter_messages()}
    name, data = logged["/state"]
    joints = message_class(name).FromString(data).joints
    assert [(j.name, j.position) for j in joints] == [("a", 0.1), ("b", 0.2), ("gripper0", 0.5)]
    name, data = logged["/camera/front"]
    image = message_class(name).FromString(data)
    assert name == "foxglove.CompressedImage" and image.data == cam.data and image.format == "jpeg"  # passed through
    assert logged["/camera/side"][0] == "foxglove.RawImage"
    name, data = logged["/safety/rejected"]
    assert message_class(name).FromString(data).info == rejected.info
    assert json.loads(logged["/policy/chunk"][1]) == chunk_json(chunk)
    assert json.loads(logged["/safety/status"][1]) == {"estop": False}

    got = chunk_json(chunk)
    assert got["t"] == pytest.approx([1 / 30, 2 / 30, 3 / 30], abs=1e-6) and got["dim1"] == [1.0, 3.0, 5.0]


def test_the_views_own_session_downsamples_the_display_keys_in_zenoh(private_bus):
    from dfmp.bus import BusConfig, Node
    from dfmp.bus.selftest import wait_for
    from dfmp.collect.view import ViewConfig, downsampling, viewed_key

    assert downsampling("arm1", 0, 0) == []
    # up to the display copies' rates the view reads them (a 500 Hz state never reaches it), above them the full stream
    slow, fast = ViewConfig("arm1"), ViewConfig("arm1", state_hz=60.0, camera_hz=30.0)
    assert [viewed_key("arm1", s, slow) for s in ("state", "command", "camera/*")] == \
        ["dfmp/arm1/display/state", "dfmp/arm1/command", "dfmp/arm1/display/camera/*"]
    assert [viewed_key("arm1", s, fast) for s in ("state", "camera/*")] == ["dfmp/arm1/state", "dfmp/arm1/camera/*"]
    # the display copies come at 30 / 10 Hz already: thinned only below that, with the copies' slack
    def display_rules(hz: float, cam_hz: float) -> dict:
        return {r["key_expr"]: r["freq"] for r in downsampling("arm1", hz, cam_hz)[0]["rules"] if "/display/" in r["key_expr"]}

    assert display_rules(30.0, 10.0) == {}
    assert display_rules(10.0, 5.0) == pytest.approx({"**/dfmp/arm1/display/state": 10 / 0.9,
                                                      "**/dfmp/arm1/display/camera/*": 5 / 0.9})
    bus = BusConfig.from_env(settings=(("downsampling", json.dumps(downsampling("arm1", 30.0, 10.0))),))
    arrivals: dict[str, list[float]] = {}
    with Node("pub", "tool", "arm1", handle_signals=False) as pub, Node("view", "tool", "arm1", config=bus, handle_signals=False) as view:
        for sub in ("state", "camera/front", "policy/chunk"):
            view.subscribe_raw(f"dfmp/arm1/{sub}", lambda k, _p: arrivals.setdefault(k, []).append(time.monotonic()))
        pubs = {sub: pub.publisher(f"dfmp/arm1/{sub}") for sub in ("state", "camera/front", "policy/chunk")}
        st = JointState(5, ("a",), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(0))
        assert wait_for(lambda: (pubs["policy/chunk"].put(st), "dfmp/arm1/policy/chunk" in arrivals)[1], 30.0, 0.2)
        arrivals.clear()
        for _ in range(60):  # ~200 Hz, paced so that best effort does not drop a burst on a loaded machine
            for p in pubs.values():
                p.put(st)
            time.sleep(0.005)
        # policy/chunk is not limited: most of its 60 arrive
        assert wait_for(lambda: len(arrivals.get("dfmp/arm1/policy/chunk", ())) >= 30, 10.0), arrivals.keys()
        time.sleep(0.5)  # let the rest arrive (or not)
    got = {k: len(v) for k, v in arrivals.items()}
    # the ingress rules pass at most one message per 1 / freq of arrival time (one more for delivery jitter), and
    # hold back part of what the unlimited key delivered
    for key, hz in (("dfmp/arm1/state", 30.0 / 0.9), ("dfmp/arm1/camera/front", 10.0 / 0.9)):
        times = arrivals.get(key, [])
        assert times, (key, got)
        assert len(times) <= 2 + hz * (times[-1] - times[0]), (key, got, times[-1] - times[0])
        assert len(times) < got["dfmp/arm1/policy/chunk"], (key, got)


def test_layout_plots_fields_that_the_view_topics_have():

    from dfmp.collect.cli_view import LAYOUT
    from dfmp.collect.mcap_schemas import SCHEMA_OF, Stream
    from dfmp.collect.view import chunk_json

    doc = json.loads(LAYOUT.read_text())
    chunk = set(chunk_json(ActionChunk(0, 33_333_333, np.zeros((2, 7), dtype=np.float32))))
    fields = {"/state": set(message_class(SCHEMA_OF[Stream.STATE]).DESCRIPTOR.fields_by_name),
              "/command": set(message_class(SCHEMA_OF[Stream.COMMAND]).DESCRIPTOR.fields_by_name), "/policy/chunk": chunk}
    paths = [p["value"] for panel in doc["configById"].values() for p in panel.get("paths", [])]
    paths += [panel["xAxisPath"]["value"] for panel in doc["configById"].values() if "xAxisPath" in panel]
    assert len(paths) >= 20
    for path in paths:  # "/topic.field[i]..." names a field the topic's messages carry
        topic, field = re.match(r"(/[a-z/_]+)\.([a-z_0-9]+)", path).groups()
        assert field in fields[topic], path
    shown = {panel.get("topicPath") or panel.get("imageMode", {}).get("imageTopic") for panel in doc["configById"].values()}
    assert {"/camera/front", "/camera/side", "/camera/wrist", "/controller/status", "/safety/status"} <= shown


@pytest.mark.timeout(240)
def test_a_websocket_client_gets_state_and_a_camera_frame_during_a_live_sim_collect(tmp_path, private_bus, child_env):
    dfmp = [sys.executable, "-m", "dfmp"]
    view = subprocess.Popen([*dfmp, "view", "--robot", "ur5", "--port", "0", "--status-hz", "0"], env=child_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    collect = None
    try:
        port = read_view_port(view.stdout)
        collect = subprocess.Popen([*dfmp, "collect", "--robot", "ur5", "--sim", "--leader", "scripted", "--episodes", "1",
                                    "--max-seconds", "4", "--keep-failures", "--cameras", "front", "--out", str(tmp_path / "c")],
                                   env=child_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
        got = first_messages(port, {"/state", "/camera/front"}, deadline_s=180)
    finally:
        for p in (collect, view):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
    assert {"/state", "/camera/front"} <= set(got), got.keys()
    joints = [j.name for j in message_class("foxglove.JointStates").FromString(got["/state"]).joints]
    assert joints[:2] == ["shoulder_pan_joint", "shoulder_lift_joint"]
    image = message_class("foxglove.CompressedImage").FromString(got["/camera/front"])
    assert image.frame_id == "front" and image.format in ("jpeg", "png") and len(image.data) > 100


def _start_view(args: list[str], env: dict[str, str]) -> tuple[subprocess.Popen, int]:
    view = subprocess.Popen([sys.executable, "-m", "dfmp", "view", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return view, read_view_port(view.stdout)


@pytest.mark.timeout(240)
def test_a_recorded_episode_plays_back_into_the_same_view(tmp_path, child_env):
    from dfmp.collect.session import CollectConfig, run_collect

    run_collect(CollectConfig(episodes=1, out=tmp_path / "c", cameras=("front",), max_seconds=1.0, keep_failures=True), progress=False)
    ep = next((tmp_path / "c" / "episodes").glob("episode_*.mcap"))
    view, port = _start_view(["--episode", str(ep), "--speed", "2", "--port", "0"], child_env)
    try:
        got = first_messages(port, {"/state", "/command", "/camera/front"}, deadline_s=120)
    finally:
        view.terminate()
        view.wait(timeout=20)
    assert {"/state", "/command", "/camera/front"} <= set(got), got.keys()
    assert message_class("foxglove.CompressedImage").FromString(got["/camera/front"]).frame_id == "front"


def test_view_arguments_are_checked_in_one_line(tmp_path):
    from typer.testing import CliRunner

    from dfmp.cli import build_app

    runner = CliRunner()
    for args, msg in ((["view", "--port", "70000"], "--port must be in 0..65535"),
                      (["view", "--robot", "a/b"], "robot id"),
                      (["view", "--episode", str(tmp_path / "none.mcap")], "does not exist"),
                      (["view", "--episode", str(tmp_path), "--speed", "0"], "--speed must be > 0"),
                      (["view", "--state-hz", "0"], "--state-hz must be in (0, 1000] Hz"),
                      (["view", "--camera-hz", "inf"], "--camera-hz must be in (0, 1000] Hz"),
                      (["view", "--status-hz", "nan"], "--status-hz must be in [0, 1000] Hz")):
        res = runner.invoke(build_app(), args)
        assert res.exit_code == 2 and msg in res.output and "Traceback" not in res.output, res.output


def test_a_view_stops_the_sdks_log_forwarding_before_the_interpreter_finalizes(monkeypatch):
    """The SDK's Rust threads log through Python's logging (taking the GIL); one that logs while the interpreter
    finalizes aborts the process (exit -6), so the first server registers the SDK's own switch-off with atexit."""
    import atexit

    import foxglove
    from foxglove import _foxglove_py

    from dfmp.collect import view

    registered = []
    monkeypatch.setattr(atexit, "register", lambda fn, *a, **k: registered.append(fn) or fn)
    monkeypatch.setattr(view, "_exit_hook", [])
    servers = [view.start_server("test", "127.0.0.1", 0, foxglove.Context()) for _ in range(2)]
    try:
        assert registered == [_foxglove_py.disable_logging]  # once per process, however many views
    finally:
        for server in servers:
            server.stop()


@pytest.mark.timeout(240)
def test_background_view_behind_collect_view_serves_the_live_bus(tmp_path, private_bus, child_env):
    from dfmp.collect.view import background_view

    with background_view("ur5", port=0) as port:
        collect = subprocess.Popen([sys.executable, "-m", "dfmp", "collect", "--robot", "ur5", "--sim", "--episodes", "1",
                                    "--max-seconds", "3", "--keep-failures", "--cameras", "none", "--out", str(tmp_path / "c")],
                                   env=child_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
        try:
            got = first_messages(port, {"/state", "/command"}, deadline_s=180)
        finally:
            collect.terminate()
            collect.wait(timeout=30)
    assert {"/state", "/command"} <= set(got), got.keys()


@pytest.mark.timeout(240)
def test_a_sim_replay_with_view_shows_the_replayed_state_commands_and_camera(tmp_path, child_env):
    from dfmp.collect.session import CollectConfig, run_collect

    run_collect(CollectConfig(episodes=1, out=tmp_path / "c", fast=True, cameras=(), max_seconds=6.0, keep_failures=True), progress=False)
    ep = next((tmp_path / "c" / "episodes").glob("episode_*.mcap"))
    replay = subprocess.Popen([sys.executable, "-m", "dfmp", "replay", str(ep), "--view", "--view-port", "0"], env=child_env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        got = first_messages(read_view_port(replay.stdout, max_lines=1), {"/state", "/command", "/camera/front"}, deadline_s=60)
        rest = replay.communicate(timeout=120)[0]
    finally:
        if replay.poll() is None:
            replay.kill()
    assert replay.returncode == 0 and "replayed" in rest, rest
    assert {"/state", "/command", "/camera/front"} <= set(got), got.keys()
    joints = message_class("foxglove.JointStates").FromString(got["/state"]).joints
    assert joints[0].name == "shoulder_pan_joint"
    assert len(message_class("dfmp.JointCommand").FromString(got["/command"]).position) == 6
    image = message_class("foxglove.CompressedImage").FromString(got["/camera/front"])
    assert image.format == "jpeg" and image.data[:2] == b"\xff\xd8"


@pytest.mark.timeout(240)
def test_a_replay_on_a_robot_node_with_view_shows_its_bus(tmp_path, private_bus, child_env):
    from dfmp.collect.session import CollectConfig, run_collect

    run_collect(CollectConfig(episodes=1, out=tmp_path / "c", fast=True, cameras=(), max_seconds=6.0, keep_failures=True), progress=False)
    ep = next((tmp_path / "c" / "episodes").glob("episode_*.mcap"))
    replay = subprocess.Popen([sys.executable, "-m", "dfmp", "replay", str(ep), "--real", "--driver", "kinematic", "--view",
                               "--view-port", "0"], env=child_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        got = first_messages(read_view_port(replay.stdout), {"/state", "/command", "/safety/status"}, deadline_s=120)
        rest = replay.communicate(timeout=120)[0]
    finally:
        if replay.poll() is None:
            replay.kill()
    assert replay.returncode == 0 and "replayed" in rest, rest
    assert {"/state", "/command", "/safety/status"} <= set(got), got.keys()
    assert message_class("dfmp.JointCommand").FromString(got["/command"]).source == "replay"
    assert json.loads(got["/safety/status"])["estop"] is False
