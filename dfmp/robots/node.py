"""The robot node: a driver (behind its safety layer and interpolator) on the Zenoh bus.

    dfmp/<rid>/command   JointCommand in  — the only command input: a sample on exactly this key (a put
                                            on dfmp/*/command or dfmp/** is dropped and counted as
                                            ``wrong_key`` in the bus counters)
    dfmp/<rid>/state     JointState out   — every driver cycle (``state_every`` = 1) or every k-th
    dfmp/<rid>/ee_pose   EndEffectorPose  — TCP poses from pin FK of the measured state, every
                                            ``ee_pose_every``-th cycle (0 = off)
    dfmp/<rid>/estop     queryable        — ``b"estop"`` (or empty) latches (anyone may), ``b"status"``
                                            only reports; clearing is JSON ``{"verb": "clear", "reason":
                                            ..., "token": <lease token> | "key": <local key>}`` from the
                                            lease holder or this machine (:mod:`dfmp.robots.lease`)
    dfmp/<rid>/lease     queryable        — one commander at a time (:class:`LeaseTable`); a command
                                            without the holder's token is dropped and counted
    dfmp/<rid>/node/robot/<name>          liveliness token (declared by :class:`dfmp.bus.Node`)

A stale command stream (nothing fresh within the watchdog timeout) makes the driver decelerate
and hold; malformed payloads are dropped and counted by the bus node; NaN / wrong-length commands
are refused by the safety layer. The node paces the driver's cycle itself (RateLoop on the wall
clock at the backend's rate) in the calling thread.

Start it in its own process with spawn (a picklable driver factory crosses the boundary)::

    from dfmp.bus import spawn_process
    p = spawn_process(run_robot_node, "ur5", DriverFactory("ur5", {"host": "192.168.1.10"}))

The e-stop reply: ``{"estop": bool, "status": "ok|clamped|rejected|idle|stale|estop",
"reason": str, "safety": {counter: n}, "bus": {counter: n}, "lease": {"holder": str | None,
"held_s", "timeout_s", "refused": {"no_lease": n, "not_holder": n}}, "cycles": n}``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from dfmp.bus import BusConfig, Node, keys
from dfmp.clock import WallClock
from dfmp.messages import EndEffectorPose, EpisodeEvent, EpisodeEventKind, JointCommand, JointState
from dfmp.rate import RateLoop
from dfmp.robots.driver import Driver, SafeDriver, make_driver
from dfmp.robots.errors import RobotError
from dfmp.robots.lease import EstopKey, LeaseError, LeaseTable, serve_lease
from dfmp.robots.safety import SafetyConfig, SafetyOutput, SafetyStatus

log = logging.getLogger("dfmp.robots.node")

ESTOP_VERBS = (b"", b"estop", b"clear", b"status")


@dataclass(frozen=True)
class DriverFactory:
    """A picklable recipe for a backend: ``make_driver(name, **kwargs)`` (crosses a spawn boundary)."""

    name: str
    kwargs: dict[str, Any] = field(default_factory=dict)

    def __call__(self) -> Driver:
        return make_driver(self.name, **self.kwargs)


class RobotNode:
    """Wires a :class:`SafeDriver` to an open bus :class:`Node` (thin adapter, no logic of its own).

    Args:
        robot: the connected safe driver.
        node: the open bus node (its ``robot_id`` names the keys).
        state_every: publish the state every k-th driver cycle (1 = at the driver rate).
        ee_pose_every: publish FK end-effector poses every k-th cycle (0 = never; pin is imported only if > 0).
        on_state: called with every published state, after it went out (e.g. a sim node publishing its
            task's object state with the same stamp).
        lease_timeout_s: the command lease lapses after this long without an admitted command [s].
    """

    def __init__(self, robot: SafeDriver, node: Node, state_every: int = 1, ee_pose_every: int = 0,
                 on_state: Callable[[JointState], None] | None = None, lease_timeout_s: float = 2.0) -> None:
        if int(state_every) < 1:
            raise RobotError(f"state_every must be >= 1, got {state_every!r}")
        if int(ee_pose_every) < 0:
            raise RobotError(f"ee_pose_every must be >= 0 (0 = off), got {ee_pose_every!r}")
        self.robot = robot
        self.node = node
        self.rid = node.robot_id
        self.state_every = int(state_every)
        self.ee_pose_every = int(ee_pose_every)
        self.cycles = 0
        self.on_state = on_state
        self._pub = node.publisher(keys.state(self.rid), display_hz=keys.DISPLAY_STATE_HZ)  # and a copy for viewers
        self._fk = None
        if self.ee_pose_every:
            from dfmp.robots.kinematics import Kinematics

            self._fk = Kinematics(robot.spec)
            self._frames = tuple(a.prefix + a.ee_frame for a in robot.spec.arms)
            self._ee_pub = node.publisher(keys.ee_pose(self.rid))
        # what the safety layer made of each fresh command: the applied one, or a counted rejection
        self._applied_pub = node.publisher(keys.command_applied(self.rid))
        self._rejected_pub = node.publisher(keys.command_rejected(self.rid))
        self._last_cmd: JointCommand | None = None  # the message behind the driver's pending command
        self._cmd_lock = threading.Lock()  # pairs a message with the cycle that judges it
        self.lease = LeaseTable(lease_timeout_s)
        self.estop_key = EstopKey(self.rid, node.config.runtime_dir)
        node.subscribe(keys.command(self.rid), JointCommand, self._on_command, with_attachment=True)
        node.queryable(keys.estop(self.rid), self._on_estop)
        serve_lease(node, self.rid, self.lease, time.monotonic_ns)  # wall time: a bus matter, even for a sim robot

    def _on_command(self, msg: JointCommand, token: bytes | None) -> None:
        if not self.lease.admit(token, time.monotonic_ns()):
            return
        with self._cmd_lock:
            self._last_cmd = msg
            self.robot.command(msg.position, msg.gripper, msg.source)

    def _on_estop(self, payload: bytes) -> bytes:
        raw = bytes(payload).strip()
        if raw.startswith(b"{"):
            self._clear(raw)
            return json.dumps(self.status()).encode()
        verb = raw.lower()
        if verb == b"clear":
            raise LeaseError("clearing the e-stop takes the lease holder or `dfmp robot estop --clear` on the robot's machine")
        if verb not in ESTOP_VERBS:
            raise RobotError(f"unknown e-stop verb {verb!r}; allowed: estop (or empty), status, or a JSON clear request")
        if verb in (b"", b"estop"):
            self.robot.estop("e-stop over the bus")
            log.warning("%s: e-stop latched over the bus", self.rid)
        return json.dumps(self.status()).encode()

    def _clear(self, raw: bytes) -> None:
        """Clear the e-stop for the lease holder (its token) or this machine (its local key); log who and why."""
        try:
            req = json.loads(raw)
            token, key, reason = str(req.get("token", "")), str(req.get("key", "")), str(req.get("reason", ""))
        except (ValueError, AttributeError):
            raise RobotError("an e-stop clear request is JSON {verb: clear, reason, token | key}") from None
        if self.lease.is_holder(token, time.monotonic_ns()):
            who = "the lease holder"
        elif self.estop_key.matches(key):
            who = "this machine (dfmp robot estop --clear)"
        else:
            self.lease.refused["not_holder"] += 1
            log.warning("%s: e-stop clear refused (not the lease holder, no local key); reason given: %s", self.rid, reason)
            raise LeaseError("clearing the e-stop takes the lease holder or `dfmp robot estop --clear` on the robot's machine")
        self.robot.clear_estop()
        log.warning("%s: e-stop cleared by %s: %s", self.rid, who, reason or "no reason given")

    def status(self) -> dict[str, Any]:
        """The e-stop reply: latch, last safety status and reason, counters."""
        last = self.robot.last_cycle
        return {
            "estop": self.robot.safety.estopped,
            "status": last.safety.status.value if last is not None else "idle",
            "reason": last.safety.reason if last is not None else "",
            "safety": self.robot.safety_counters(),
            "bus": self.node.counters.as_dict(),
            "lease": self.lease.status(time.monotonic_ns()),
            "cycles": self.cycles,
        }

    def cycle(self) -> None:
        """One driver cycle, then publish the state (every ``state_every`` cycles)."""
        with self._cmd_lock:
            verdict, msg = self.robot.step().safety, self._last_cmd
        if msg is not None:
            judged = judged_command(msg, verdict)
            if judged is not None:
                (self._applied_pub if isinstance(judged, JointCommand) else self._rejected_pub).put(judged)
        self.cycles += 1
        if self.cycles % self.state_every == 0:
            st = self.robot.read_state()
            self._pub.put(st)
            if self.on_state is not None:
                self.on_state(st)
        if self._fk is not None and self.cycles % self.ee_pose_every == 0:
            st = self.robot.read_state()
            self._ee_pub.put(EndEffectorPose(st.stamp_ns, self._frames, self._fk.fk(st.position)))

    def spin(self, max_cycles: int | None = None) -> None:
        """Cycle at the driver's rate until the node is stopping (SIGINT/SIGTERM) or ``max_cycles``."""
        loop = RateLoop(self.robot.rate_hz, WallClock())
        while not self.node.stopping and (max_cycles is None or self.cycles < max_cycles):
            loop.sleep()
            self.cycle()
        log.info("%s: stopped after %d cycles; %s", self.rid, self.cycles, loop.stats())


def judged_command(msg: JointCommand, verdict: SafetyOutput) -> JointCommand | EpisodeEvent | None:
    """What the safety layer made of ``msg`` in the cycle that judged it.

    Returns the command it passed (the clamped target (n,) [rad] and grippers (g,), with ``msg``'s
    stamp and source), a REJECTED :class:`EpisodeEvent` naming source and reason, or None when the
    cycle judged no fresh command.
    """
    if verdict.status is SafetyStatus.REJECTED:
        return EpisodeEvent(msg.stamp_ns, EpisodeEventKind.REJECTED, -1, f"{msg.source}: {verdict.reason}")
    if verdict.new_target:
        return JointCommand(msg.stamp_ns, verdict.q_target.copy(), verdict.gripper.copy(), msg.source)
    return None


def run_robot_node(
    robot_id: str,
    driver_factory: Callable[[], Driver],
    name: str = "driver",
    safety: SafetyConfig | None = None,
    bus: BusConfig | None = None,
    state_every: int = 1,
    ee_pose_every: int = 0,
    ready: Any = None,
    lease_timeout_s: float = 2.0,
) -> None:
    """Process entry point: build and connect the backend, join the bus, cycle until SIGTERM, hold, close.

    Args:
        robot_id: the namespace (``dfmp/<robot_id>/...``).
        driver_factory: builds the (unconnected) backend, e.g. ``DriverFactory("ur5", {"host": ...})``.
        name: node name (liveliness ``dfmp/<rid>/node/robot/<name>``).
        safety: watchdog / margins; defaults when None.
        bus: bus config; ``BusConfig.from_env()`` when None.
        state_every: publish the state every k-th cycle.
        ee_pose_every: publish FK end-effector poses every k-th cycle (0 = off).
        ready: an Event (``dfmp.bus.process.event()``) set once the node serves the bus.
        lease_timeout_s: the command lease lapses after this long without an admitted command [s].
    """
    robot = SafeDriver(driver_factory(), safety)
    # The bus first: a second process for a robot that is already served is refused before it connects.
    with Node(name, kind="robot", robot_id=robot_id, config=bus, exclusive=True) as node, robot:
        adapter = RobotNode(robot, node, state_every, ee_pose_every, lease_timeout_s=lease_timeout_s)
        if ready is not None:
            ready.set()
        try:
            adapter.spin()
        finally:
            adapter.estop_key.remove()
