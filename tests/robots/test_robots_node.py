"""The robot node in its own process, over real Zenoh: state stream, own-namespace commands, watchdog, e-stop."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from dfmp.bus import Node, keys, spawn_process, stop_process
from dfmp.bus import process as bproc
from dfmp.bus.selftest import wait_for
from dfmp.messages import EndEffectorPose, JointCommand, JointState, encode
from dfmp.robots.cli_driver import register
from dfmp.robots.kinematics import Kinematics
from dfmp.robots.lease import CommandLease, LeaseError, check_free
from dfmp.robots.node import DriverFactory, run_robot_node
from dfmp.robots.safety import SafetyConfig
from dfmp.robots.spec import get_robot_spec

RID = "r2nodetest"
cli_app = typer.Typer()
register(cli_app)




def stream(pub, q: np.ndarray, seconds: float, hz: float = 30.0) -> None:
    for _ in range(int(seconds * hz)):
        pub.put(JointCommand(time.time_ns(), q, np.array([1.0]), source="test"))
        time.sleep(1.0 / hz)


def test_robot_node_over_zenoh() -> None:
    spec = get_robot_spec("ur5")
    ready = bproc.event()
    p = spawn_process(
                run_robot_node,
        RID,
        DriverFactory("kinematic", {"robot": "ur5"}),
        safety=SafetyConfig(watchdog_timeout_s=0.2),
        ee_pose_every=25,
        ready=ready,
    )
    states: list[JointState] = []
    lock = threading.Lock()

    def on_state(s: JointState) -> None:
        with lock:
            states.append(s)

    def latest() -> JointState:
        with lock:
            return states[-1]

    try:
        assert ready.wait(60), "robot node did not come up"
        with Node("tester", kind="tool", robot_id=RID, handle_signals=False) as node:
            node.subscribe(keys.state(RID), JointState, on_state)
            poses: list[EndEffectorPose] = []
            node.subscribe(keys.ee_pose(RID), EndEffectorPose, poses.append)
            assert wait_for(lambda: len(states) > 50 and len(poses) > 2)
            assert poses[-1].frames == ("tcp",)
            np.testing.assert_allclose(poses[-1].pose, Kinematics(spec).fk(spec.q_home), atol=1e-9)
            assert (RID, "robot", "driver") in node.alive_nodes()
            # one state per driver cycle (state_every=1), counted against the node's own cycle count: whatever
            # rate this machine achieves (that is measured by `make bench`), every cycle publishes its state
            def cycles() -> int:
                return int(json.loads(node.get(keys.estop(RID), b"status")[0])["cycles"])

            c0, n0 = cycles(), len(states)
            assert wait_for(lambda: cycles() >= c0 + 200)
            c1, n1 = cycles(), len(states)
            assert abs((n1 - n0) - (c1 - c0)) <= 0.1 * (c1 - c0) + 10, (n1 - n0, c1 - c0)
            np.testing.assert_allclose(latest().position, spec.q_home, atol=1e-12)
            assert latest().names == spec.joint_names

            # commands for another robot are never followed
            other = node.publisher(keys.command("someoneelse"))
            stream(other, spec.q_home + 0.5, 0.3)
            np.testing.assert_allclose(latest().position, spec.q_home, atol=1e-12)

            # its own command stream, under the lease, is followed (interpolated, within limits), gripper too
            own = CommandLease(node, RID, holder="test")
            own.acquire()
            node.session.put(keys.command(RID), b"garbage")  # dropped and counted
            goal = spec.q_home + 0.3
            stream(own, goal, 1.0)
            assert wait_for(lambda: np.allclose(latest().position, goal, atol=1e-6), 15.0)  # a deadline, not a rate: a loaded host is slow
            assert latest().gripper[0] > 0.9

            # a stream that stops: the watchdog holds (status says so)
            stream(own, spec.q_home - 0.3, 0.2)  # moving back... and silence (events and cycle counts, no sleeps)
            def status() -> dict:
                return json.loads(node.get(keys.estop(RID), b"status")[0])

            assert wait_for(lambda: status()["status"] == "stale", 10.0)
            st = status()
            assert st["safety"]["stale"] >= 1 and not st["estop"] and st["bus"]["malformed"] == 1

            def at_rest() -> bool:  # unchanged over 100 driver cycles
                q, c = latest().position.copy(), cycles()
                return wait_for(lambda: cycles() >= c + 100, 10.0) and np.allclose(latest().position, q, atol=1e-12)

            assert wait_for(at_rest, 10.0)
            q_held = latest().position.copy()

            # e-stop over the bus (the `dfmp robot estop` command) latches: commands are ignored until cleared
            res = CliRunner().invoke(cli_app, ["robot", "estop", RID])
            assert res.exit_code == 0 and "LATCHED" in res.output, res.output
            st = json.loads(node.get(keys.estop(RID), b"status")[0])
            assert st["estop"]
            stream(own, spec.q_home, 0.3)
            np.testing.assert_allclose(latest().position, q_held, atol=1e-12)
            st = own.clear_estop("test: the cell is clear")
            assert not st["estop"]
            stream(own, spec.q_home, 1.0)
            assert wait_for(lambda: np.allclose(latest().position, spec.q_home, atol=1e-6), 15.0)
    finally:
        code = stop_process(p, timeout_s=5.0)
    assert code == 0, f"robot node exit code {code}"


def test_robot_cli_lists_drivers_and_explains_mistakes() -> None:
    runner = CliRunner()
    res = runner.invoke(cli_app, ["robot", "drivers"])
    assert res.exit_code == 0 and "panda (alias of franka)" in res.output and "kinematic" in res.output
    res = runner.invoke(cli_app, ["robot", "node", "--driver", "kuka"])
    assert res.exit_code == 2 and "unknown driver 'kuka'" in res.output
    res = runner.invoke(cli_app, ["robot", "node", "--driver", "ur5"])
    assert res.exit_code == 2 and "needs --host" in res.output
    res = runner.invoke(cli_app, ["robot", "estop", "nobodyhere", "--timeout-s", "0.3"])
    assert res.exit_code == 2 and "no answer from dfmp/nobodyhere/estop" in res.output


def test_wildcard_commands_move_nothing_and_are_counted() -> None:
    import zenoh

    rid = "r2wildcard"
    spec = get_robot_spec("ur5")
    ready = bproc.event()
    p = spawn_process(run_robot_node, rid, DriverFactory("kinematic", {"robot": "ur5"}), ready=ready)
    states: list[JointState] = []
    try:
        assert ready.wait(60), "robot node did not come up"
        with Node("tester", kind="tool", robot_id=rid, handle_signals=False) as node:
            node.subscribe(keys.state(rid), JointState, states.append)
            assert wait_for(lambda: len(states) > 10)
            goal = encode(JointCommand(time.time_ns(), spec.q_home + 0.3, np.array([1.0]), source="intruder"))
            for _ in range(30):  # 1 s at 30 Hz on each wildcard that covers dfmp/<rid>/command
                for key in ("dfmp/*/command", "dfmp/**", f"dfmp/{rid}/*", f"dfmp/{rid}/**"):
                    node.session.put(key, goal, congestion_control=zenoh.CongestionControl.BLOCK)  # none dropped
                time.sleep(1 / 30)
            time.sleep(0.2)
            np.testing.assert_allclose(states[-1].position, spec.q_home, atol=1e-12)
            st = json.loads(node.get(keys.estop(rid), b"status")[0])
            assert st["bus"]["wrong_key"] == 120 and st["bus"]["received"] == 0, st["bus"]
            assert st["safety"].get("ok", 0) == 0
            # a status query on a wildcard is refused too (the e-stop queryable answers its exact key only)
            from dfmp.bus import RpcError

            with pytest.raises(RpcError, match="exact key"):
                node.get("dfmp/*/estop", b"clear")
    finally:
        assert stop_process(p, timeout_s=5.0) == 0


# A commander in its own process: takes the lease, streams the home pose + 0.2 rad until killed.
_COMMANDER = r"""
import sys, time
import numpy as np
from dfmp.bus import Node
from dfmp.messages import JointCommand
from dfmp.robots.lease import CommandLease
from dfmp.robots.spec import get_robot_spec
rid = sys.argv[1]
q = get_robot_spec("ur5").q_home + 0.2
with Node("first", kind="tool", robot_id=rid, handle_signals=False) as node:
    cmd = CommandLease(node, rid, holder="first-commander")
    cmd.acquire()
    print("leased", flush=True)
    while True:
        cmd.put(JointCommand(time.time_ns(), q, np.array([0.0]), source="first"))
        time.sleep(1 / 30)
"""


def test_one_commander_at_a_time() -> None:
    rid = "r2lease"
    spec = get_robot_spec("ur5")
    ready = bproc.event()
    # a long lease timeout: the first commander's lease can only go with its liveliness token
    p = spawn_process(run_robot_node, rid, DriverFactory("kinematic", {"robot": "ur5"}), ready=ready, lease_timeout_s=60.0)
    first = None
    states: list[JointState] = []
    try:
        assert ready.wait(60), "robot node did not come up"
        first = subprocess.Popen([sys.executable, "-c", _COMMANDER, rid], stdout=subprocess.PIPE, text=True)
        assert first.stdout.readline().strip() == "leased"
        with Node("second", kind="tool", robot_id=rid, handle_signals=False) as node:
            node.subscribe(keys.state(rid), JointState, states.append)
            second = CommandLease(node, rid, holder="second-commander")
            with pytest.raises(LeaseError, match=r"leased by first-commander \[pid \d+\]"):
                second.acquire(timeout_s=2.0)
            res = CliRunner().invoke(cli_app, ["robot", "status", rid])
            assert res.exit_code == 0 and f"commanded by first-commander [pid {first.pid}]" in res.output, res.output
            with pytest.raises(LeaseError, match=r"already commanded by first-commander"):  # what `dfmp deploy` checks
                check_free(rid)
            # a bare publisher (no lease token) and the refused commander's commands are dropped and counted
            bare = node.publisher(keys.command(rid))
            for _ in range(10):
                bare.put(JointCommand(time.time_ns(), spec.q_home - 0.2, np.array([1.0]), source="stray"))
                assert not second.put(JointCommand(time.time_ns(), spec.q_home - 0.2, np.array([1.0]), source="second"))
                time.sleep(0.01)
            assert wait_for(lambda: np.allclose(states[-1].position, spec.q_home + 0.2, atol=1e-6), 5.0)
            st = json.loads(node.get(keys.estop(rid), b"status")[0])
            assert st["lease"]["refused"]["not_holder"] == 10 and second.dropped == 10, st["lease"]
            # anyone may latch the e-stop; only the holder or the robot's machine may clear it
            json.loads(node.get(keys.estop(rid), b"estop")[0])
            with pytest.raises(LeaseError, match="takes the lease holder"):
                second.clear_estop("I am not the holder")
            from dfmp.bus import RpcError

            with pytest.raises(RpcError, match="takes the lease holder"):
                node.get(keys.estop(rid), b"clear")
            assert json.loads(node.get(keys.estop(rid), b"status")[0])["estop"]
            res = CliRunner().invoke(cli_app, ["robot", "estop", rid, "--clear", "--reason", "test: cell checked"])
            assert res.exit_code == 0 and "released" in res.output, res.output

            # the first commander dies: its liveliness token goes, and with it the lease
            first.kill()
            first.wait()
            assert wait_for(lambda: json.loads(node.get(keys.estop(rid), b"status")[0])["lease"]["holder"] is None, 10.0)
            second.acquire(timeout_s=2.0)
            for _ in range(30):
                assert second.put(JointCommand(time.time_ns(), spec.q_home, np.array([1.0]), source="second"))
                time.sleep(1 / 30)
            assert wait_for(lambda: np.allclose(states[-1].position, spec.q_home, atol=1e-6), 5.0)
            res = CliRunner().invoke(cli_app, ["robot", "status", rid])
            assert "commanded by second-commander" in res.output, res.output
    finally:
        if first is not None and first.poll() is None:
            first.kill()
        assert stop_process(p, timeout_s=5.0) == 0


def test_lease_lapses_after_its_timeout() -> None:
    from dfmp.robots.lease import LeaseTable

    table = LeaseTable(timeout_s=0.5)
    tok = table.acquire("a", "id-a", 0)
    assert table.admit(tok.encode(), 400_000_000)  # renews: alive until 0.9 s
    with pytest.raises(LeaseError, match="leased by a"):
        table.acquire("b", "id-b", 800_000_000)
    assert not table.admit(None, 800_000_000) and table.refused == {"no_lease": 0, "not_holder": 1}
    tok_b = table.acquire("b", "id-b", 950_000_000)  # lapsed: b takes it
    assert not table.admit(tok.encode(), 1_000_000_000) and table.refused["not_holder"] == 2
    assert table.admit(tok_b.encode(), 1_000_000_000)
    table.holder_gone("id-b")
    assert table.status(1_000_000_000)["holder"] is None
    assert not table.admit(tok_b.encode(), 1_000_000_000) and table.refused["no_lease"] == 1


def test_check_free_is_free_when_no_robot_node_answers():
    check_free("nolease")  # nobody answers within its 1.5 s of asking again: no robot node, nothing to refuse
