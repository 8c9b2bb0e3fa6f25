"""Replay a recorded episode's commands on a robot node in real time (``dfmp replay --real``)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from dfmp.bus import BusConfig, Node, keys
from dfmp.collect.errors import CollectError
from dfmp.collect.nodes import driver_options
from dfmp.messages import JointCommand, JointState
from dfmp.robots.lease import CommandLease


def replay_on_robot(episode: Any, driver: str, driver_kwargs: dict | None = None, bus: BusConfig | None = None, max_start_gap_rad: float = 0.8) -> Any:
    """Replay ``episode``'s commands on a robot node (its safety layer and interpolator) in real time.

    Refuses to start if the robot is more than ``max_start_gap_rad`` away from the episode's first
    recorded state (naming the joints). Returns a :class:`dfmp.collect.lockstep.ReplayResult` whose
    errors compare the robot's measured joints with the recorded ones at every command time.
    """
    from dfmp.bus import process as bproc
    from dfmp.bus import spawn_process, stop_process
    from dfmp.bus.process import wait_ready
    from dfmp.collect.lockstep import ReplayResult
    from dfmp.collect.mcap_schemas import Stream
    from dfmp.collect.teleop import alignment_gaps
    from dfmp.robots.node import DriverFactory, run_robot_node

    rid = episode.metadata.robot
    cmds = sorted(episode.streams.get(Stream.COMMAND, []), key=lambda m: m.stamp_ns)
    states = sorted(episode.streams.get(Stream.STATE, []), key=lambda m: m.stamp_ns)
    if not cmds or not states:
        raise CollectError(f"{episode.path}: no commands or states to replay")
    kwargs = driver_options(driver, rid, driver_kwargs or {})
    bus = bus or BusConfig.from_env()
    ready = bproc.event()
    p = spawn_process(run_robot_node, rid, DriverFactory(driver, kwargs), name="dfmp-robot", bus=bus, ready=ready)
    latest: dict[str, Any] = {}
    try:
        wait_ready({"robot": p}, {"robot": ready}, 120.0, CollectError)
        with Node("replay", kind="tool", robot_id=rid, config=bus) as node:
            node.subscribe(keys.state(rid), JointState, lambda m: latest.__setitem__("q", m.position))
            pub = CommandLease(node, rid, holder="replay")
            pub.acquire()
            deadline = time.monotonic() + 5.0
            while "q" not in latest:
                if time.monotonic() > deadline:
                    raise CollectError(f"no state from the {rid} robot node")
                time.sleep(0.02)
            gaps = alignment_gaps(states[0].position, latest["q"], max_start_gap_rad, episode.metadata.joint_names or None)
            if gaps:
                raise CollectError(f"the robot is too far from the episode's start to replay: {', '.join(map(str, gaps))}")
            origin = cmds[0].stamp_ns
            rec_t = np.array([s.stamp_ns - origin for s in states])
            rec_q = np.stack([s.position for s in states])
            errs = []
            t0 = time.perf_counter_ns()
            for c in cmds:
                t_rel = c.stamp_ns - origin
                while time.perf_counter_ns() - t0 < t_rel:
                    time.sleep(0.0005)
                i = int(np.argmin(np.abs(rec_t - t_rel)))
                if abs(int(rec_t[i]) - t_rel) <= 3_000_000:
                    errs.append(float(np.max(np.abs(latest["q"] - rec_q[i]))))
                pub.put(JointCommand(time.time_ns(), c.position, c.gripper, "replay"))
    finally:
        stop_process(p)
    e = np.asarray(errs) if errs else np.zeros(1)
    return ReplayResult(float(e.max()), float(e.mean()), len(cmds), False, None)
