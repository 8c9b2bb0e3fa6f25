"""The process bodies of a live collection (leader, camera, teleop), each with its typed frozen config.

    leader node   (leader)   any registered leader read at ``rate_hz`` -> ``dfmp/<rid>/leader`` (JointCommand,
                             source ``leader:<name>``); ``collect/leader`` ``{"seed": s}`` starts an episode
                             (:meth:`Leader.start_episode`, after :meth:`Leader.align` on the follower's state
                             for a leader without joints) and replies its plan; ``collect/keys`` (UTF-8 keys
                             typed in collect's terminal) feeds a keyboard leader and replies ``{"bound": n}``
    camera node   (camera)   :mod:`dfmp.robots.cameras.node` (shared with ``dfmp deploy``)
    teleop        (teleop)   TeleopService (TeleopBridge): leader + state -> ``dfmp/<rid>/command`` under the lease;
                             ``collect/teleop`` ``pause`` | ``resume`` | ``status``. ``dfmp collect`` runs it inside
                             the leader node (``LeaderNodeConfig.teleop``: one bus hop from a reading to its
                             command); the teleop node runs it on its own for any ``leader`` publisher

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

__all__ = ["CameraNodeConfig", "LeaderNodeConfig", "RobotNodeConfig", "TeleopNodeConfig", "TeleopService", "control_key",
           "driver_options", "run_camera_node", "run_leader_node", "run_robot", "run_teleop_node"]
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
class TeleopNodeConfig:
    """Teleop node: robot id, the start alignment the leader must be within [rad], the ramp speed to
    it [rad/s], and whether it commands from the start (else after ``resume``)."""

    robot_id: str
    max_start_gap_rad: float = 0.8
    ramp_speed_rad_s: float = 1.0
    start_active: bool = False


@dataclass(frozen=True)
class LeaderNodeConfig:
    """Leader node: robot id, the registered leader's name and constructor options, read rate [Hz], and
    ``teleop``: run the teleop bridge in this process on every reading (what ``dfmp collect`` does: the
    command leaves one bus hop after the reading instead of two), or None to leave it to a teleop node."""

    robot_id: str
    leader: str
    options: dict[str, Any] = field(default_factory=dict)
    rate_hz: float = 100.0
    teleop: TeleopNodeConfig | None = None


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
        teleop = TeleopService(node, config.teleop) if config.teleop is not None else None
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
            sample = JointCommand(r.stamp_ns, r.q, r.gripper, source)
            if teleop is not None:  # the command first: it is what the robot waits for
                teleop.on_leader(sample)
            pub.put(sample)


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


class TeleopService:
    """The teleop bridge on a node: the follower's state in, each leader sample through
    :class:`~dfmp.collect.teleop.TeleopBridge` to a command out under the robot's lease, and the
    ``collect/teleop`` control (``pause`` | ``resume`` | ``status``). A teleop node feeds it from the ``leader``
    stream; a leader node with ``teleop`` set calls :meth:`on_leader` on every reading (no bus hop).

    Every ``status`` reply says the phase, its message, and the counts of leader ``samples`` seen, ``commands``
    sent and samples ``rejected``. Refusals are logged (once a second) with the joints and gaps. A non-finite
    leader sample is dropped and counted; the bridge carries on with the next."""

    def __init__(self, node: Node, config: TeleopNodeConfig) -> None:
        from dfmp.collect.teleop import TeleopBridge, TeleopConfig

        rid = config.robot_id
        self.bridge = TeleopBridge(TeleopConfig(max_start_gap_rad=config.max_start_gap_rad,
                                                ramp_speed_rad_s=config.ramp_speed_rad_s))
        self.st: dict[str, Any] = {"q": None, "active": config.start_active, "last_warn": 0.0, "phase": "paused",
                                   "message": "", "samples": 0, "commands": 0}
        self._lock = threading.Lock()
        self._lease = CommandLease(node, rid, holder="teleop (collect)")  # commands only under the robot's lease
        node.subscribe(keys.state(rid), JointState, self._on_state)
        node.queryable(control_key(rid, "teleop"), self._on_control)

    def _on_state(self, msg: JointState) -> None:
        self.st["q"] = msg.position

    def on_leader(self, msg: JointCommand) -> None:
        """One leader sample: a command under the lease, a counted drop, or a (logged) refusal."""
        from dfmp.collect.teleop import TeleopPhase

        st, q = self.st, self.st["q"]
        with self._lock:
            if not st["active"] or q is None or q.shape != msg.position.shape:
                return
            out = self.bridge.step_sample(msg.stamp_ns, msg.position, msg.gripper, q)
            st["samples"] += 1
            if out is not None:
                st["phase"], st["message"] = out.phase.value, out.message
                st["commands"] += out.command is not None
        if out is None:
            if time.monotonic() - st["last_warn"] > 1.0:
                st["last_warn"] = time.monotonic()
                log.warning("dropped a non-finite leader sample (%d so far)", self.bridge.rejected)
        elif out.command is not None:
            self._lease.put(out.command)
        elif out.phase is TeleopPhase.REFUSED and time.monotonic() - st["last_warn"] > 1.0:
            st["last_warn"] = time.monotonic()
            log.warning("%s", out.message)

    def _on_control(self, payload: bytes) -> bytes:
        st = self.st
        verb = bytes(payload).decode().strip()
        with self._lock:
            if verb == "pause":
                st["active"] = False
                st["phase"] = "paused"
            elif verb == "resume":
                self.bridge.reset()
                st["active"] = True
            elif verb != "status":
                raise CollectError(f"unknown teleop verb {verb!r}; allowed: pause, resume, status")
            return json.dumps({"phase": st["phase"], "message": st["message"], "rejected": self.bridge.rejected,
                               "samples": st["samples"], "commands": st["commands"]}).encode()


def run_teleop_node(config: TeleopNodeConfig, bus: BusConfig | None = None, ready: Any = None) -> None:
    """Process: the teleop bridge between ``leader`` and ``state`` -> ``command`` (:class:`TeleopService`).

    ``dfmp collect`` runs the bridge inside the leader node instead (``LeaderNodeConfig.teleop``); this node
    bridges any process that publishes ``leader`` samples.
    """
    with Node("teleop", kind="teleop", robot_id=config.robot_id, config=bus) as node:
        service = TeleopService(node, config)
        node.subscribe(keys.leader(config.robot_id), JointCommand, service.on_leader)
        if ready is not None:
            ready.set()
        node.wait()
