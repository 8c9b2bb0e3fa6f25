"""Teleop without a Gello: what the end-effector leaders cost at the teleop rate.

- one end-effector leader read with a moving target (a key press each read: mink IK warm-started from the
  last joint target), p50 / p99, against the 10 ms period of the 100 Hz leader loop;
- key press -> command: a key typed on a pseudo-terminal, read by collect's terminal reader (``KeyReader``,
  this process), handed to a keyboard leader node (``collect/keys``), read at 100 Hz, turned into a command
  by the teleop bridge in the leader's process (as ``dfmp collect`` runs it); this process stands for the
  robot (lease, state) and times the first command that moved. The leader loop's period adds 0-10 ms by itself.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np

from dfmp.bench._util import pct, quick, row
from dfmp.bus import BusConfig

B = "teleop"


def bench_ee_read() -> list[dict]:
    from dfmp.collect.leaders import make_leader

    leader = make_leader("keyboard", robot="ur5")
    n = 200 if quick() else 1000
    dt: list[float] = []
    for k in range(n + 20):
        leader.feed_keys("i" if (k // 10) % 2 == 0 else "k")  # 5 mm steps back and forth along x
        t0 = time.perf_counter()
        leader.read()
        if k >= 20:
            dt.append(time.perf_counter() - t0)
    return [
        row(B, "end-effector leader read (IK, moving target) p50", pct(dt, 50), "ms"),
        row(B, "end-effector leader read (IK, moving target) p99", pct(dt, 99), "ms", "<= 10"),
    ]


def measure_key_to_command(n: int, bus: BusConfig | None = None) -> np.ndarray:
    """Key typed -> first command that moved [s], (n,) (see the module docstring)."""
    from dfmp.bus import Node, keys, spawn_process, stop_process
    from dfmp.bus import process as bproc
    from dfmp.collect.errors import CollectError
    from dfmp.collect.keyboard import KeyReader
    from dfmp.collect.live import ask
    from dfmp.collect.nodes import LeaderNodeConfig, TeleopNodeConfig, control_key, run_leader_node
    from dfmp.messages import JointCommand, JointState
    from dfmp.robots.lease import LeaseTable, serve_lease
    from dfmp.robots.spec import get_robot_spec

    rid = "benchkeys"
    spec = get_robot_spec("ur5")
    bus = bus or BusConfig.from_env()
    teleop = TeleopNodeConfig(rid, start_active=True)  # the bridge in the leader's process, as dfmp collect runs it
    plans = {"leader": (run_leader_node, LeaderNodeConfig(rid, "keyboard", {"robot": "ur5"}, 100.0, teleop=teleop))}
    events = {name: bproc.event() for name in plans}
    procs = {name: spawn_process(t, c, bus=bus, ready=events[name], name=f"dfmp-{name}-bench") for name, (t, c) in plans.items()}
    master, slave = os.openpty()
    lat: list[float] = []
    moved = threading.Event()
    last: list[np.ndarray | None] = [None]
    try:
        bproc.wait_ready(procs, events, 120.0, CollectError)
        with Node("bench", kind="tool", robot_id=rid, config=bus) as node:
            def on_cmd(msg: JointCommand) -> None:
                if last[0] is not None and np.max(np.abs(msg.position - last[0])) > 1e-6:
                    moved.set()
                last[0] = msg.position

            node.subscribe(keys.command(rid), JointCommand, on_cmd)
            serve_lease(node, rid, LeaseTable())  # this process stands for the robot: it grants the lease
            state_pub = node.publisher(keys.state(rid))
            q, z = spec.q_home, np.zeros(spec.n_joints)
            for _ in range(20):
                state_pub.put(JointState(time.time_ns(), spec.joint_names, q, z, z, np.zeros(1)))
                time.sleep(0.05)
            with KeyReader(on_keys=lambda text: ask(node, control_key(rid, "keys"), text.encode(), timeout_s=1.0), fd=slave):
                for k in range(n + 5):
                    moved.clear()
                    t0 = time.perf_counter()
                    os.write(master, b"i" if (k // 10) % 2 == 0 else b"k")
                    if moved.wait(1.0) and k >= 5:
                        lat.append(time.perf_counter() - t0)
                    time.sleep(0.03)
    finally:
        os.close(master)
        os.close(slave)
        for p in procs.values():
            stop_process(p)
    return np.asarray(lat)


def bench_key_to_command() -> list[dict]:
    n = 60 if quick() else 300
    lat = measure_key_to_command(n)
    return [
        row(B, "key press -> command (terminal reader, leader node at 100 Hz with the teleop bridge) p50", pct(lat, 50), "ms"),
        row(B, "key press -> command p99", pct(lat, 99), "ms", "<= 20"),
        row(B, "key presses that moved the command", len(lat) / n * 100, "%", "100"),
    ]


def run() -> list[dict]:
    return bench_ee_read() + bench_key_to_command()
