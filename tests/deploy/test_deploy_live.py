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

from dfmp.bus import Node, keys
from dfmp.bus.selftest import wait_for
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
            # 30 Hz commands from the controller, while chunks keep coming
            with lock:
                n0 = len(commands)
            time.sleep(1.5)
            with lock:
                window = [t for t, _ in commands[n0:]]
            rate = (len(window) - 1) / (window[-1] - window[0])
            assert 24.0 < rate < 36.0, f"command rate {rate:.1f} Hz"
            assert all(c.source == "controller" for _, c in commands)
            st = json.loads(node.get(status_key(RID), timeout_s=3.0)[0])
            assert st["status"] == "ok" and st["policy_alive"], st

            os.kill(dep.processes["policy"].pid, signal.SIGKILL)  # no goodbye: the token and chunks just stop
            assert wait_for(lambda: json.loads(node.get(status_key(RID), timeout_s=3.0)[0])["status"]
                            in ("hold_timeout", "hold_stale"), 5.0)
            time.sleep(1.0)
            st = json.loads(node.get(status_key(RID), timeout_s=3.0)[0])
            assert st["status"] in ("hold_timeout", "hold_stale"), st
            assert "no fresh chunk" in st["reason"] or "plan ended" in st["reason"], st
            assert not st["policy_alive"], st
            with lock:
                held = [c.position for _, c in commands[-5:]]
                last_states = states[-50:]
            assert all(np.array_equal(h, held[0]) for h in held)  # the same hold target, again and again
            q = np.stack([s.position for s in last_states])
            assert np.all(q >= spec.q_min) and np.all(q <= spec.q_max)
            assert np.abs(last_states[-1].velocity).max() < 0.05  # at rest
            assert np.all(np.isfinite(q))
            # it holds: no motion over the last 50 states. (Not "at the held target": the tiny
            # policy may have pushed the arm against the task's pillar, which stops it short.)
            spread = np.ptp(q, axis=0).max()
            assert spread < 0.01, f"the sim robot still moves {spread:.4f} rad while holding"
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
    goal on dfmp/<rid>/objects with each state, the policy node appends it, chunks and commands flow."""
    rid = "deployobj"
    chunks: list[ActionChunk] = []
    objects: list[JointState] = []
    commands: list[JointCommand] = []
    with Node("e2e-watch-obj", kind="tool", robot_id=rid, handle_signals=False) as node:
        node.subscribe(keys.chunk(rid), ActionChunk, chunks.append)
        node.subscribe(keys.objects(rid), JointState, objects.append)
        node.subscribe(keys.command(rid), JointCommand, commands.append)
        dep = launch(rid, avoid_run, robot="ur5", sim_task="avoid", chunk_timeout_s=0.4, device="cpu")
        try:
            assert wait_for(lambda: len(chunks) >= 3 and len(commands) >= 10, 30.0), (len(chunks), len(commands))
            assert objects and objects[-1].position.shape == (3,) and objects[-1].names == ("goal_x", "goal_y", "goal_z")
            st = json.loads(node.get(status_key(rid), timeout_s=3.0)[0])
            assert st["status"] == "ok" and st["policy_alive"], st
        finally:
            dep.stop()
    assert not any(dep.alive().values())
