"""`dfmp deploy --sim --view`: a Foxglove WebSocket client connected to the live view beside a live sim
deploy receives the robot state, the policy's current chunk as a trajectory, and the controller's and the
robot's safety status; a busy view port is refused in one line."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest

from dfmp.collect.mcap_schemas import message_class
from dfmp.collect.view_client import first_messages, read_view_port


@pytest.mark.timeout(300)
def test_deploy_sim_view_streams_the_state_the_chunk_and_the_status(tiny_run, child_env):
    deploy = subprocess.Popen([sys.executable, "-m", "dfmp", "deploy", "--checkpoint", str(tiny_run), "--sim", "--task", "avoid",
                               "--robot-id", "deployview", "--device", "cpu", "--duration", "240", "--view", "--view-port", "0"],
                              env=child_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL)
    want = {"/state", "/policy/chunk", "/controller/status", "/safety/status"}
    try:
        got = first_messages(read_view_port(deploy.stdout), want, deadline_s=180)
    finally:
        deploy.terminate()
        try:
            deploy.wait(timeout=60)
        except subprocess.TimeoutExpired:
            deploy.kill()
    assert want <= set(got), got.keys()
    joints = message_class("foxglove.JointStates").FromString(got["/state"]).joints
    assert [j.name for j in joints][:2] == ["shoulder_pan_joint", "shoulder_lift_joint"]
    chunk = json.loads(got["/policy/chunk"])  # the plan as a trajectory: one (T,) array per action dim vs t [s]
    T = len(chunk["t"])
    assert T > 1 and chunk["t"] == sorted(chunk["t"]) and len(chunk["actions"]) == T and len(chunk["dim0"]) == T
    assert "status" in json.loads(got["/controller/status"])
    assert json.loads(got["/safety/status"])["estop"] is False


def test_deploy_view_on_a_busy_port_fails_in_one_line(tiny_run):
    from typer.testing import CliRunner

    from dfmp.cli import build_app

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        res = CliRunner().invoke(build_app(), ["deploy", "--checkpoint", str(tiny_run), "--sim", "--robot-id", "deployviewbusy",
                                               "--device", "cpu", "--duration", "1", "--view", "--view-port", str(port)])
    assert res.exit_code == 2 and f"cannot listen on 127.0.0.1:{port}" in res.output and "Traceback" not in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1, res.output
