"""The process bodies of a live collection (leader, camera, teleop), each with its typed frozen config.

    leader node   (leader)   any registered leader read at ``rate_hz`` -> ``dfmp/<rid>/leader`` (JointCommand,
                             source ``leader:<name>``); ``collect/leader`` ``{"seed": s}`` starts an episode
                             (:meth:`Leader.start_episode`, after :meth:`Leader.align` on the follower's state
                             for a leader without joints) and replies its plan; ``collect/keys`` (UTF-8 keys
                             typed in collect's terminal) feeds a keyboard leader and replies ``{"bound": n}``
    camera node   (camera)   :mod:`dfmp.robots.cameras.node` (shared with ``dfmp deploy``)
    teleop node   (teleop)   TeleopBridge: leader + state -> ``dfmp/<rid>/command``; ``collect/teleop``
                             ``pause`` | ``resume`` | ``status``

The sim robot is :mod:`dfmp.sim.node`, a real robot :mod:`dfmp.robots.node`. Every entry point is
``run_*(config, bus=None, ready=None)``: ``ready`` is an Event set once the node serves the bus.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from dfmp.bus import BusConfig, Node, keys
from dfmp.clock import WallClock
from dfmp.collect.errors import CollectError, LeaderError
from dfmp.messages import JointCommand, JointState
from dfmp.robots.cameras.node import CameraNodeConfig, run_camera_node

__all__ = ["CameraNodeConfig", "LeaderNodeConfig", "RobotNodeConfig", "TeleopNodeConfig", "control_key", "driver_options",
           "run_camera_node", "run_leader_node", "run_robot", "run_teleop_node"]
from dfmp.robots.lease import CommandLease

log = logging.getLogger("dfmp.collect.nodes")


def control_key(rid: str, verb: str) -> str:
    """Private control keys of a live collection: ``dfmp/<rid>/collect/<verb>``."""
    return f"{keys.ns(rid)}/collect/{keys.check_id(verb, 'verb')}"


def driver_options(driver: str, robot: str, kwargs: dict) -> dict:
    """``kwargs`` for the registered driver ``driver``, plus ``robot=<robot>`` when the backend stands in
    for any robot (its class says so: ``Driver.stands_in``, the hardware-free ``kinematic`` backend);
    ur5 and franka know their robot. Unknown names raise the registry's error listing the known ones."""
    from dfmp.robots.driver import driver_class

    out = dict(kwargs)
    if driver_class(driver).stands_in:
        out.setdefault("robot", robot)
    return out


@dataclass(frozen=True)
class RobotNodeConfig:
    """A real robot node: robot id, the driver recipe (``dfmp.robots.node.DriverFactory``), and the
    end-effector pose period in driver cycles (0: off)."""

    robot_id: str
    factory: Any
    ee_pose_every: int = 0


def run_robot(config: RobotNodeConfig, bus: BusConfig | None = None, ready: Any = None) -> None:
    """Process: :func:`dfmp.robots.node.run_robot_node` from a :class:`RobotNodeConfig`."""
    from dfmp.robots.node import run_robot_node

    run_robot_node(config.robot_id, config.factory, bus=bus, ready=ready, ee_pose_every=config.ee_pose_every)


@dataclass(frozen=True)
class LeaderNodeConfig:
    """Leader node: robot id, the registered leader's name and constructor options, read rate [Hz]."""

    robot_id: str
    leader: str
    options: dict[str, Any] = field(default_factory=dict)
    rate_hz: float = 100.0


@dataclass(frozen=True)
class TeleopNodeConfig:
    """Teleop node: robot id, the start alignment the leader must be within [rad], the ramp speed to
    it [rad/s], and whether it commands from the start (else after ``resume``)."""

    robot_id: str
    max_start_gap_rad: float = 0.8
    ramp_speed_rad_s: float = 1.0
    start_active: bool = False


def run_leader_node(config: LeaderNodeConfig, bus: BusConfig | None = None, ready: Any = None) -> None:
    """Process: read a leader at ``rate_hz`` and publish its readings on ``leader`` (see the module docstring).

    A leader that does not stream between episodes (the scripted expert) publishes only after its
    first ``collect/leader`` query. A failed read is counted (logged the first time and every 100th) and the
    cycle skipped; the loop goes on, and without fresh commands the robot's watchdog holds. A leader
    that cannot connect ends the process with its one-line error (``spawn_process``: exit code 2).
    """
    from dfmp.collect.leaders import LEADERS
    from dfmp.rate import RateLoop

    cls = LEADERS.get(config.leader)
    lead = cls(**config.options)
    rid = config.robot_id
    active = [cls.streams_between_episodes]
    errors = [0]
    lock = threading.Lock()
    with lead, Node(config.leader, kind="leader", robot_id=rid, config=bus) as node:
        pub = node.publisher(keys.leader(rid))
        follower = LatestState()
        if cls.starts_from_follower:
            node.subscribe(keys.state(rid), JointState, follower.put)

        def on_episode(payload: bytes) -> bytes:
            seed = json.loads(bytes(payload) or b"{}").get("seed", 0)
            if not isinstance(seed, int) or isinstance(seed, bool):
                raise CollectError(f"episode seed must be an integer, got {seed!r}")
            if cls.starts_from_follower:  # from the state after the sim's reset, which came before this query
                st = follower.fresh(timeout_s=5.0)
                if st is None:
                    raise CollectError(f"no state from robot {rid!r} within 5 s: the {config.leader} leader starts from it")
            with lock:
                if cls.starts_from_follower:
                    lead.align(st.position, st.gripper)
                plan = lead.start_episode(seed)
                active[0] = True
            return json.dumps(plan).encode()

        def on_keys(payload: bytes) -> bytes:
            with lock:
                return json.dumps({"bound": lead.feed_keys(bytes(payload).decode("utf-8", errors="replace"))}).encode()

        node.queryable(control_key(rid, "leader"), on_episode)
        if cls.terminal_keys:
            node.queryable(control_key(rid, "keys"), on_keys)
        if ready is not None:
            ready.set()
        loop = RateLoop(config.rate_hz, WallClock())
        source = f"leader:{config.leader}"
        while not node.stopping:
            loop.sleep()
            with lock:
                if not active[0]:
                    continue
                try:
                    r = lead.read()
                except LeaderError as e:  # one failed bus read: skip the cycle, keep going
                    errors[0] += 1
                    if errors[0] == 1 or errors[0] % 100 == 0:  # an unplugged device fails every cycle: one line a second
                        log.warning("leader read failed (%d so far): %s", errors[0], e)
                    continue
            pub.put(JointCommand(r.stamp_ns, r.q, r.gripper, source))


class LatestState:
    """The latest :class:`JointState` from a subscription, and a wait for a fresh one."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._msg: JointState | None = None
        self.received = 0

    def put(self, msg: JointState) -> None:
        with self._cond:
            self._msg, self.received = msg, self.received + 1
            self._cond.notify_all()

    def fresh(self, timeout_s: float, skip: int = 1) -> JointState | None:
        """The latest state once ``skip + 1`` more have arrived since this call (``skip`` covers one already in
        flight, e.g. sent before a reset that this call follows), waiting up to ``timeout_s`` [s]; None if they
        did not come. Arrivals are counted, not stamps compared, so a robot's clock need not match this one."""
        with self._cond:
            want = self.received + skip + 1
            if not self._cond.wait_for(lambda: self.received >= want, timeout_s):
                return None
            return self._msg


def run_teleop_node(config: TeleopNodeConfig, bus: BusConfig | None = None, ready: Any = None) -> None:
    """Process: the teleop bridge between ``leader`` and ``state`` -> ``command``.

    ``collect/teleop`` with ``pause`` stops commanding; ``resume`` re-checks the alignment and ramps; every
    reply says the phase, its message, and the counts of leader ``samples`` seen, ``commands`` sent and
    samples ``rejected``.
    Refusals are logged (once a second) with the joints and gaps. A non-finite leader sample is
    dropped and counted (``rejected`` in the status reply); the bridge carries on with the next.
    """
    from dfmp.collect.teleop import TeleopBridge, TeleopConfig, TeleopPhase

    rid = config.robot_id
    bridge = TeleopBridge(TeleopConfig(max_start_gap_rad=config.max_start_gap_rad, ramp_speed_rad_s=config.ramp_speed_rad_s))
    st: dict[str, Any] = {"q": None, "active": config.start_active, "last_warn": 0.0, "phase": "paused", "message": "",
                          "samples": 0, "commands": 0}
    lock = threading.Lock()
    with Node("teleop", kind="teleop", robot_id=rid, config=bus) as node:
        pub = CommandLease(node, rid, holder="teleop (collect)")  # commands only under the robot's lease

        def on_state(msg: JointState) -> None:
            st["q"] = msg.position

        def on_leader(msg: JointCommand) -> None:
            q = st["q"]
            with lock:
                if not st["active"] or q is None or q.shape != msg.position.shape:
                    return
                out = bridge.step_sample(msg.stamp_ns, msg.position, msg.gripper, q)
                st["samples"] += 1
                if out is not None:
                    st["phase"], st["message"] = out.phase.value, out.message
                    st["commands"] += out.command is not None
            if out is None:
                if time.monotonic() - st["last_warn"] > 1.0:
                    st["last_warn"] = time.monotonic()
                    log.warning("dropped a non-finite leader sample (%d so far)", bridge.rejected)
            elif out.command is not None:
                pub.put(out.command)
            elif out.phase is TeleopPhase.REFUSED and time.monotonic() - st["last_warn"] > 1.0:
                st["last_warn"] = time.monotonic()
                log.warning("%s", out.message)

        def on_control(payload: bytes) -> bytes:
            verb = bytes(payload).decode().strip()
            with lock:
                if verb == "pause":
                    st["active"] = False
                    st["phase"] = "paused"
                elif verb == "resume":
                    bridge.reset()
                    st["active"] = True
                elif verb != "status":
                    raise CollectError(f"unknown teleop verb {verb!r}; allowed: pause, resume, status")
                return json.dumps({"phase": st["phase"], "message": st["message"], "rejected": bridge.rejected,
                                   "samples": st["samples"], "commands": st["commands"]}).encode()

        node.subscribe(keys.state(rid), JointState, on_state)
        node.subscribe(keys.leader(rid), JointCommand, on_leader)
        node.queryable(control_key(rid, "teleop"), on_control)
        if ready is not None:
            ready.set()
        node.wait()
