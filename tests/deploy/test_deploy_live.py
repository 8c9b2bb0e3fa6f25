"""End to end over real Zenoh processes: sim robot node, policy node (tiny DFMP), controller node.
Chunks arrive, the controller commands the sim UR5 at 30 Hz; the policy killed mid-run -> the
controller reports the hold and the robot comes to rest within its limits."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from dfmp.bus import Node, keys
from dfmp.bus.selftest import wait_for
from dfmp.deploy.errors import DeployError
from dfmp.deploy.nodes import ObjectStates, launch, status_key
from dfmp.messages import ActionChunk, JointCommand, JointState
from dfmp.robots.spec import get_robot_spec

RID = "deploye2e"


def test_live_deploy_then_policy_killed(tiny_run):
    spec = get_robot_spec("ur5")
    chunks: list[ActionChunk] = []
    commands: list[tuple[float, JointCommand]] = []
    states: list[JointState] = []
    lock = threading.Lock()

    def keep(lst, item):
        with lock:
            lst.append(item)

    with Node("e2e-watch", kind="tool", robot_id=RID, handle_signals=False) as node:
        node.subscribe(keys.chunk(RID), ActionChunk, lambda c: keep(chunks, c))
        node.subscribe(keys.command(RID), JointCommand, lambda c: keep(commands, (time.monotonic(), c)))
        node.subscribe(keys.state(RID), JointState, lambda s: keep(states, s))
        dep = launch(RID, tiny_run, robot="ur5", sim_task="avoid", chunk_timeout_s=0.4, device="cpu")
        try:
            assert wait_for(lambda: len(chunks) >= 3, 30.0), f"{len(chunks)} chunks arrived"
            # the controller keeps commanding while chunks keep coming (counts: the rate is bench's job)
            with lock:
                n0, c0 = len(commands), len(chunks)
            assert wait_for(lambda: len(commands) >= n0 + 30 and len(chunks) >= c0 + 2, 30.0), (len(commands) - n0, len(chunks) - c0)
            with lock:
                assert all(c.source == "controller" for _, c in commands)
            st = json.loads(node.get(status_key(RID), timeout_s=3.0)[0])
            assert st["status"] == "ok" and st["policy_alive"], st
            assert st["commands"] >= n0 + 30 and st["rate"]["cycles"] >= st["commands"]

            os.kill(dep.processes["policy"].pid, signal.SIGKILL)  # no goodbye: the token and chunks just stop
            def held_and_gone() -> bool:  # the chunk timeout can fire before the policy's liveliness token is dropped
                st = json.loads(node.get(status_key(RID), timeout_s=3.0)[0])
                return st["status"] in ("hold_timeout", "hold_stale") and not st["policy_alive"]

            assert wait_for(held_and_gone, 15.0)
            st = json.loads(node.get(status_key(RID), timeout_s=3.0)[0])
            assert st["status"] in ("hold_timeout", "hold_stale"), st
            assert "no fresh chunk" in st["reason"] or "plan ended" in st["reason"], st
            assert not st["policy_alive"], st

            def settled() -> bool:  # 50 states at rest: the arm stopped on the hold (a slowed sim takes longer)
                with lock:
                    tail = states[-50:]
                return len(tail) == 50 and all(np.abs(x.velocity).max() < 0.05 for x in tail)

            assert wait_for(settled, 20.0), states[-1].velocity
            with lock:
                held = [c.position for _, c in commands[-5:]]
                last_states = states[-50:]
            assert all(np.array_equal(h, held[0]) for h in held)  # the same hold target, again and again
            q = np.stack([s.position for s in last_states])
            assert np.all(q >= spec.q_min) and np.all(q <= spec.q_max)
            assert np.all(np.isfinite(q))
            # it holds: no motion over the last 50 states. (Not "at the held target": the tiny
            # policy may have pushed the arm against the task's pillar, which stops it short.)
            spread = np.ptp(q, axis=0).max()
            assert spread < 0.01, f"the sim robot still moves {spread:.4f} rad while holding"
            # dfmp deploy's supervisor says so: status process_died naming the policy (the CLI exits 1 on it)
            from rich.console import Console

            from dfmp.deploy.cli import _supervise

            summary = _supervise(dep, RID, Console(quiet=True), 5.0, 0, "avoid", 0)
            assert summary["status"] == "process_died" and summary["died"] == ["policy"], summary
        finally:
            dep.stop()
    assert not any(dep.alive().values())


def test_object_states_complete_robot_states_and_drop_bad_messages():
    objs = ObjectStates(3)
    assert objs.complete(np.zeros(7)) is None  # no object state yet: skipped, counted
    objs.add(JointState(5, ("a", "b"), np.zeros(2), np.zeros(2), np.zeros(2)))  # wrong length
    objs.add(JointState(6, ("a", "b", "c"), np.array([1.0, np.nan, 0.0]), np.zeros(3), np.zeros(3)))  # NaN
    objs.add(JointState(7, ("a", "b", "c"), np.array([1.0, 2.0, 3.0]), np.zeros(3), np.zeros(3)))
    objs.add(JointState(4, ("a", "b", "c"), np.array([9.0, 9.0, 9.0]), np.zeros(3), np.zeros(3)))  # older: ignored
    assert objs.complete(np.arange(7.0)).tolist() == [0, 1, 2, 3, 4, 5, 6, 1, 2, 3]
    assert objs.counters == {"objects": 2, "objects_dropped": 2, "states_without_objects": 1}


def test_live_deploy_of_a_checkpoint_that_observes_the_task_objects(avoid_run):
    """The avoid checkpoint observes q, gripper and the goal (10 values): the sim robot node publishes the
    goal on dfmp/<rid>/objects with each state, the policy node appends it, chunks and commands flow (with a switch
    blend of 3 steps, which controller and policy node both take; a negative one is refused before anything starts)."""
    rid = "deployobj"
    with pytest.raises(DeployError, match="blend_steps must be an int >= 0"):
        launch(rid, avoid_run, robot="ur5", sim_task="avoid", device="cpu", blend_steps=-1)
    chunks: list[ActionChunk] = []
    objects: list[JointState] = []
    commands: list[JointCommand] = []
    with Node("e2e-watch-obj", kind="tool", robot_id=rid, handle_signals=False) as node:
        node.subscribe(keys.chunk(rid), ActionChunk, chunks.append)
        node.subscribe(keys.objects(rid), JointState, objects.append)
        node.subscribe(keys.command(rid), JointCommand, commands.append)
        dep = launch(rid, avoid_run, robot="ur5", sim_task="avoid", chunk_timeout_s=0.4, device="cpu", blend_steps=3)
        try:
            assert wait_for(lambda: len(chunks) >= 3 and len(commands) >= 10, 30.0), (len(chunks), len(commands))
            assert objects and objects[-1].position.shape == (3,) and objects[-1].names == ("goal_x", "goal_y", "goal_z")
            st = json.loads(node.get(status_key(rid), timeout_s=3.0)[0])
            assert st["status"] == "ok" and st["policy_alive"], st
        finally:
            dep.stop()
    assert not any(dep.alive().values())


def test_a_camera_checkpoint_deploys_live_in_sim_and_moves_the_arm(camera_run):
    """The sim node renders the checkpoint's camera at its size; frames reach the policy, chunks flow, the arm moves."""
    from dfmp.deploy.nodes import policy_status_key
    from dfmp.messages import CameraFrame

    rid = "deploycam"
    frames: list[CameraFrame] = []
    chunks: list[ActionChunk] = []
    commands: list[JointCommand] = []
    states: list[JointState] = []
    with Node("e2e-watch-cam", kind="tool", robot_id=rid, handle_signals=False) as node:
        node.subscribe(keys.camera(rid, "front"), CameraFrame, frames.append)
        node.subscribe(keys.chunk(rid), ActionChunk, chunks.append)
        node.subscribe(keys.command(rid), JointCommand, commands.append)
        node.subscribe(keys.state(rid), JointState, states.append)
        dep = launch(rid, camera_run, robot="ur5", sim_task="pick_place", chunk_timeout_s=0.5, device="cpu")
        try:
            assert dep.processes["robot"].entry_point == "dfmp.sim.node.run_sim_node"  # the same sim node as dfmp collect's
            assert wait_for(lambda: len(frames) >= 5 and len(chunks) >= 3 and len(commands) >= 20, 60.0), \
                (len(frames), len(chunks), len(commands))
            assert (frames[-1].width, frames[-1].height) == (32, 32)
            st = json.loads(node.get(policy_status_key(rid), timeout_s=3.0)[0])
            assert st["waiting_for"] == [] and st["streams"]["camera/front"]["count"] > 0 and st["chunks"] >= 3, st
            assert st["features"] == ["state/arm", "state/objects", "images/front"]
            q = np.stack([s.position for s in states[-200:]])
            assert np.ptp(q, axis=0).max() > 1e-3  # commanded: the arm moved
        finally:
            dep.stop()
    assert not any(dep.alive().values())


def test_a_stream_that_stops_is_reported_by_name(camera_run):
    """The policy node alone, fed by this test: once camera frames stop, its status names camera/front."""
    from dfmp.bus import BusConfig, spawn_process, stop_process
    from dfmp.bus import process as bproc
    from dfmp.deploy.nodes import PolicyNodeConfig, policy_status_key, run_policy_node
    from dfmp.messages import CameraFrame
    from dfmp.train.checkpoint import load_config

    rid = "deploystream"
    spec = get_robot_spec("ur5")
    ready = bproc.event()
    p = spawn_process(run_policy_node, rid, PolicyNodeConfig(str(camera_run), "ur5", device="cpu", stream_timeout_s=1.0),
                      bus=BusConfig.from_env(), ready=ready)
    chunks: list[ActionChunk] = []
    try:
        assert ready.wait(120.0)
        with Node("feeder", kind="tool", robot_id=rid, handle_signals=False) as node:
            node.subscribe(keys.chunk(rid), ActionChunk, chunks.append)
            sp, op, cp = node.publisher(keys.state(rid)), node.publisher(keys.objects(rid)), node.publisher(keys.camera(rid, "front"))
            z, names = np.zeros(spec.n_joints), spec.joint_names
            n_obj = load_config(camera_run)["shapes"]["obs_dim"] - spec.n_joints - spec.n_arms
            img = np.zeros((32, 32, 3), np.uint8).tobytes()

            def status() -> dict:
                return json.loads(node.get(policy_status_key(rid), timeout_s=3.0)[0])

            def feed(frames: bool) -> None:
                t = time.time_ns()
                sp.put(JointState(t, names, spec.q_home, z, z, np.zeros(1)))
                op.put(JointState(t, tuple(f"o{i}" for i in range(n_obj)), np.zeros(n_obj), np.zeros(n_obj), np.zeros(n_obj)))
                if frames:
                    cp.put(CameraFrame(t, "front", 32, 32, "rgb8", img, 0))

            k = 0
            while not (chunks and status()["waiting_for"] == []):
                feed(True)
                k += 1
                assert k < 3000, status()
                time.sleep(0.01)
            k = 0
            while status()["waiting_for"] != ["camera/front"]:
                feed(False)  # state and objects go on, frames stopped
                k += 1
                assert k < 3000, status()
                time.sleep(0.01)
    finally:
        stop_process(p)


def test_deploy_runs_live_sim_episodes_with_evals_seeds_and_reports_an_interval(avoid_run):
    """`dfmp deploy --sim --episodes 2 --json`: two resets of the real graph, judged by the sim's task monitor."""
    from typer.testing import CliRunner

    from dfmp.cli import build_app
    from dfmp.deploy.eval import EvalConfig, wilson_interval

    res = CliRunner().invoke(build_app(), ["deploy", "--checkpoint", str(avoid_run), "--sim", "--task", "avoid",
                                           "--robot-id", "deployeps", "--episodes", "2", "--json", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output.strip().splitlines()[-1])
    assert out["status"] in ("ok", "hold_timeout", "hold_stale", "waiting"), out
    assert out["episodes"] == 2 and [e["seed"] for e in out["per_episode"]] == EvalConfig(task="avoid", episodes=2).episode_seeds()
    assert out["successes"] == sum(e["success"] for e in out["per_episode"])
    assert out["ci95"] == list(wilson_interval(out["successes"], 2))
    # an episode that did not succeed ran its full sim time (avoid: 150 ticks at 30 Hz), judged on the sim clock
    assert all(e["success"] or e["sim_s"] >= 5.0 for e in out["per_episode"])
    assert out["commands"] > 0
    # the share of real time the sim kept, from its own skipped-tick count (a loaded CI machine may skip some)
    assert all(0.0 < e["realtime"] <= 1.0 for e in out["per_episode"])
    assert abs(out["sim_realtime_factor"] - sum(e["realtime"] for e in out["per_episode"]) / 2) < 1e-9


def _gone(pid: int) -> bool:
    """The process exited (no /proc entry, or a zombie nobody reaped yet)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return any(line.startswith("State:") and "Z" in line.split()[1] for line in f)
    except FileNotFoundError:
        return True


def test_children_die_with_their_parent_even_on_sigkill():
    """spawn_process children get SIGTERM when the process that started them dies (PR_SET_PDEATHSIG)."""
    import subprocess
    import sys

    script = ("import time\nfrom dfmp.bus import spawn_process\n"
              "if __name__ == '__main__':\n    p = spawn_process(time.sleep, 120)\n    print(p.pid, flush=True)\n    time.sleep(120)\n")
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        assert not _gone(child)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        assert wait_for(lambda: _gone(child), 20.0), f"child {child} outlived its SIGKILLed parent"
    finally:
        parent.kill()


def test_the_robot_holds_when_its_controller_dies(tiny_run):
    """SIGKILL of the controller: commands stop, the sim node's safety watchdog reports stale and the arm comes to rest."""
    rid = "deployctrl"
    commands: list[JointCommand] = []
    states: list[JointState] = []
    with Node("e2e-watch-ctrl", kind="tool", robot_id=rid, handle_signals=False) as node:
        node.subscribe(keys.command(rid), JointCommand, commands.append)
        node.subscribe(keys.state(rid), JointState, states.append)
        dep = launch(rid, tiny_run, robot="ur5", sim_task="avoid", chunk_timeout_s=0.4, device="cpu")
        try:
            assert wait_for(lambda: len(commands) >= 10, 30.0), len(commands)

            def safety() -> dict:
                return json.loads(node.get(keys.estop(rid), b"status", timeout_s=3.0)[0])

            os.kill(dep.processes["controller"].pid, signal.SIGKILL)
            assert wait_for(lambda: safety()["status"] == "stale", 10.0), safety()
            assert safety()["safety"]["stale"] >= 1
            # decelerates within its limits and comes to rest (the controller that commanded it is gone): a
            # window of 100 states within 0.01 rad (a loaded host's first still instant can be a settling wrist's
            # turning point), then it holds there for 100 more (contact with the scene may nudge it)
            def rest() -> bool:
                return len(states) >= 100 and np.ptp(np.stack([s.position for s in states[-100:]]), axis=0).max() < 0.01

            assert wait_for(rest, 10.0), np.ptp(np.stack([s.position for s in states[-100:]]), axis=0)
            n = len(states)
            held = np.stack([s.position for s in states[n - 100:n]]).mean(0)
            assert wait_for(lambda: len(states) >= n + 100, 10.0)
            q = np.stack([s.position for s in states[n:n + 100]])
            assert np.abs(q - held).max() < 0.01
        finally:
            dep.stop()
    assert not any(dep.alive().values())


def test_a_bimanual_ee_checkpoint_deploys_live_in_sim_and_moves_both_arms(bimanual_ee_run):
    """Two Pandas, end-effector actions: 16-D EE chunks (8 per arm) flow, the controller solves IK per arm, and
    both arms of the sim node move."""
    from dfmp.messages import ActionSpace

    cfg = json.loads((bimanual_ee_run / "config.json").read_text())
    assert cfg["action_space"] == "ee" and cfg["robot"] == "panda_bimanual" and cfg["shapes"]["action_dim"] == 16
    rid = "deploybi"
    chunks: list[ActionChunk] = []
    commands: list[JointCommand] = []
    states: list[JointState] = []
    spec = get_robot_spec("panda_bimanual")
    with Node("e2e-watch-bi", kind="tool", robot_id=rid, handle_signals=False) as node:
        node.subscribe(keys.chunk(rid), ActionChunk, chunks.append)
        node.subscribe(keys.command(rid), JointCommand, commands.append)
        node.subscribe(keys.state(rid), JointState, states.append)
        dep = launch(rid, bimanual_ee_run, robot="panda_bimanual", sim_task="cup_stack", chunk_timeout_s=0.5, device="cpu")
        try:
            assert wait_for(lambda: len(chunks) >= 3 and len(commands) >= 20, 60.0), (len(chunks), len(commands))
            assert chunks[-1].action_space is ActionSpace.EE and chunks[-1].actions.shape[1] == 16
            assert commands[-1].position.shape == (14,) and commands[-1].gripper.shape == (2,)
            q = np.stack([s.position for s in states[-200:]])
            for sl in spec.joint_slices():  # each arm moved
                assert np.ptp(q[:, sl], axis=0).max() > 1e-3
            st = json.loads(node.get(status_key(rid), timeout_s=3.0)[0])
            assert st["status"] == "ok" and st["policy_alive"], st
        finally:
            dep.stop()
    assert not any(dep.alive().values())


def test_processes_that_leave_cleanly_on_ctrl_c_are_stopped_not_died():
    # Ctrl-C reaches the whole process group: the children may exit before `dfmp deploy` looks at them.
    import sys

    from dfmp.bus import spawn_process
    from dfmp.bus.selftest import interrupted_main
    from dfmp.deploy.nodes import Deployment

    procs = {"controller": spawn_process(sys.exit, 0), "policy": spawn_process(sys.exit, 3),
             "camera": spawn_process(interrupted_main)}  # a KeyboardInterrupt in the child
    try:
        for p in procs.values():
            p.join(60)
        assert procs["camera"].exitcode == 130  # EXIT_INTERRUPTED, no traceback
        dep = Deployment("ctrlc", procs)
        assert dep.died(stopping=True) == ["policy"]  # exit 3 is a crash, stopping or not
        assert dep.died() == ["controller", "policy", "camera"]
    finally:
        for p in procs.values():
            if p.is_alive():
                p.kill()
