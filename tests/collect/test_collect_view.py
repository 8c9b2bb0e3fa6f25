"""The live view: a Foxglove WebSocket client connected to `dfmp view` receives a joint state and a camera
frame while a live sim collect runs; the component converts every viewed message and drops bad ones."""

from __future__ import annotations

import asyncio
import json
import os
import re
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dfmp.collect.mcap_schemas import message_class
from dfmp.messages import ActionChunk, CameraFrame, JointState, encode

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


def test_live_view_component_forwards_each_stream_and_drops_malformed():
    import foxglove

    from dfmp.collect.view import LiveView

    ctx = foxglove.Context()
    view = LiveView("arm1", ctx, max_hz=0)
    st = JointState(5, ("a", "b"), np.array([0.1, 0.2]), np.zeros(2), np.zeros(2), np.array([0.5]))
    assert view.on_payload("dfmp/arm1/state", encode(st)) == "/state"
    cam = CameraFrame(6, "front", 2, 1, "rgb8", bytes(6), 3)
    assert view.on_payload("dfmp/arm1/camera/front", encode(cam)) == "/camera/front"
    chunk = ActionChunk(7, 33_333_333, np.arange(6, dtype=np.float32).reshape(3, 2), start_offset=1)
    assert view.on_payload("dfmp/arm1/policy/chunk", encode(chunk)) == "/policy/chunk"
    assert view.on_payload("dfmp/arm2/state", encode(st)) is None  # another robot's namespace
    assert view.on_payload("dfmp/arm1/state", b"garbage") is None
    view.on_status(b"{not json", 8)
    view.on_status(json.dumps({"status": "hold"}).encode(), 9)
    assert view.counters == {"/state": 1, "/camera/front": 1, "/policy/chunk": 1, "/controller/status": 1, "malformed": 2, "skipped": 0}

    arrival = iter(range(0, 3_000_000_000, 250_000_000))  # samples arriving 0.25 s apart
    capped = LiveView("arm1", ctx, max_hz=1.0, now_ns=lambda: next(arrival))  # at most one a second per key
    results = [capped.on_payload("dfmp/arm1/state", encode(st)) for _ in range(5)]
    assert results == ["/state", None, None, None, "/state"] and capped.counters["skipped"] == 3
    assert capped.on_payload("dfmp/arm1/camera/front", encode(cam)) == "/camera/front"  # each key on its own

    from dfmp.collect.view import chunk_json

    got = chunk_json(chunk)
    assert got["t"] == pytest.approx([1 / 30, 2 / 30, 3 / 30], abs=1e-6) and got["dim1"] == [1.0, 3.0, 5.0]


def test_layout_file_names_the_view_topics():
    from dfmp.collect.cli_view import LAYOUT

    doc = json.loads(LAYOUT.read_text())
    text = json.dumps(doc["configById"])
    for topic in ("/camera/front", "/state.joints", "/command.joints", "/policy/chunk", "/controller/status"):
        assert topic in text


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2]) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("MUJOCO_GL", "egl")
    return env


async def _receive(port: int, want: set[str], deadline_s: float) -> dict[str, bytes]:
    """The first message of each topic in ``want`` (Foxglove WebSocket protocol: advertise, subscribe, binary
    message data). A subscription the server did not take yet (it can answer "unknown channel" right
    after advertising one) is sent again each second until a message arrives."""
    import websockets

    got: dict[str, bytes] = {}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None) as ws:
        channels: dict[str, int] = {}
        subs: dict[int, str] = {}
        end = time.monotonic() + deadline_s
        next_try = 0.0
        while time.monotonic() < end and not want <= set(got):
            if time.monotonic() >= next_try:
                new = []
                for topic, cid in channels.items():
                    if topic in want and topic not in got:
                        sid = len(subs) + 1
                        subs[sid] = topic
                        new.append({"id": sid, "channelId": cid})
                if new:
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                next_try = time.monotonic() + 1.0
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "advertise":
                    channels.update({ch["topic"]: ch["id"] for ch in m["channels"]})
                    next_try = 0.0
            elif msg[0] == MESSAGE_DATA:
                sid, _log_time = struct.unpack_from("<IQ", msg, 1)
                got.setdefault(subs[sid], bytes(msg[13:]))
    return got


@pytest.mark.timeout(240)
def test_a_websocket_client_gets_state_and_a_camera_frame_during_a_live_sim_collect(tmp_path, private_bus):
    dfmp = [sys.executable, "-m", "dfmp"]
    view = subprocess.Popen([*dfmp, "view", "--robot", "ur5", "--port", "0", "--status-hz", "0"], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    collect = None
    try:
        seen = []
        while (line := view.stdout.readline()) and not (m := re.search(r"ws://127\.0\.0\.1:(\d+)", line)) and len(seen) < 50:
            seen.append(line)
        assert m, seen
        port = int(m.group(1))
        collect = subprocess.Popen([*dfmp, "collect", "--robot", "ur5", "--sim", "--leader", "scripted", "--episodes", "1",
                                    "--max-seconds", "4", "--keep-failures", "--cameras", "front", "--out", str(tmp_path / "c")],
                                   env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
        got = asyncio.run(_receive(port, {"/state", "/camera/front"}, deadline_s=180))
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


def _start_view(args: list[str]) -> tuple[subprocess.Popen, int]:
    view = subprocess.Popen([sys.executable, "-m", "dfmp", "view", *args], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = []
    while (line := view.stdout.readline()) and not (m := re.search(r"ws://127\.0\.0\.1:(\d+)", line)) and len(seen) < 50:
        seen.append(line)
    assert m, seen
    return view, int(m.group(1))


@pytest.mark.timeout(240)
def test_a_recorded_episode_plays_back_into_the_same_view(tmp_path):
    from dfmp.collect.session import CollectConfig, run_collect

    run_collect(CollectConfig(episodes=1, out=tmp_path / "c", cameras=("front",), max_seconds=1.0, keep_failures=True), progress=False)
    ep = next((tmp_path / "c" / "episodes").glob("episode_*.mcap"))
    view, port = _start_view(["--episode", str(ep), "--speed", "2", "--port", "0"])
    try:
        got = asyncio.run(_receive(port, {"/state", "/command", "/camera/front"}, deadline_s=120))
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
                      (["view", "--episode", str(tmp_path), "--speed", "0"], "--speed must be > 0")):
        res = runner.invoke(build_app(), args)
        assert res.exit_code == 2 and msg in res.output and "Traceback" not in res.output, res.output


@pytest.mark.timeout(240)
def test_background_view_behind_collect_view_serves_the_live_bus(tmp_path, private_bus):
    from dfmp.collect.view import background_view

    with background_view("ur5", port=0) as port:
        collect = subprocess.Popen([sys.executable, "-m", "dfmp", "collect", "--robot", "ur5", "--sim", "--episodes", "1",
                                    "--max-seconds", "3", "--keep-failures", "--cameras", "none", "--out", str(tmp_path / "c")],
                                   env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
        try:
            got = asyncio.run(_receive(port, {"/state", "/command"}, deadline_s=180))
        finally:
            collect.terminate()
            collect.wait(timeout=30)
    assert {"/state", "/command"} <= set(got), got.keys()
