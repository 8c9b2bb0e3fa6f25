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

from dfmp.collect.mcap_schemas import protobuf_fields, protobuf_records
from dfmp.messages import ActionChunk, CameraFrame, JointState, encode

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


def test_live_view_component_forwards_each_stream_and_drops_malformed():
    import foxglove

    from dfmp.collect.view import LiveView

    ctx = foxglove.Context()
    view = LiveView("arm1", ctx)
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
    assert view.counters == {"/state": 1, "/camera/front": 1, "/policy/chunk": 1, "/controller/status": 1, "malformed": 2}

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
    import websockets

    got: dict[str, bytes] = {}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None) as ws:
        channels: dict[int, str] = {}
        subs: dict[int, str] = {}
        end = time.monotonic() + deadline_s
        while time.monotonic() < end and not want <= set(got):
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.1, end - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "advertise":
                    new = []
                    for ch in m["channels"]:
                        channels[ch["id"]] = ch["topic"]
                        if ch["topic"] in want and ch["topic"] not in subs.values():
                            sid = len(subs) + 1
                            subs[sid] = ch["topic"]
                            new.append({"id": sid, "channelId": ch["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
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
    joints = [protobuf_fields(v)[1].decode() for k, v in protobuf_records(got["/state"]) if k == 2]  # JointStates.joints[].name
    assert joints[:2] == ["shoulder_pan_joint", "shoulder_lift_joint"]
    image = protobuf_fields(got["/camera/front"])  # CompressedImage: 2 data, 3 format, 4 frame_id
    assert image[4] == b"front" and image[3] in (b"jpeg", b"png") and len(image[2]) > 100
