"""The live deployment: policy node and controller node over Zenoh (thin adapters over the components),
the sim robot node, and :func:`launch`, which starts robot, policy and controller as
separate spawned processes (``dfmp deploy``).

    robot node       (dfmp.robots.node)  dfmp/<rid>/state      JointState, 500 Hz      ← dfmp/<rid>/command
                                    dfmp/<rid>/objects    JointState (sim only: the task's object state, same stamp)
    policy node      (here)         dfmp/<rid>/policy/chunk ActionChunk, every T_a steps, inferred on a worker thread
    controller node  (here)         dfmp/<rid>/command    JointCommand, 30 Hz
                                    dfmp/<rid>/controller/status  queryable -> JSON (status, reason, policy_alive, timing)

The controller watches the policy's liveliness token, so a dead policy is told from a slow one; in
both cases no fresh chunk within the timeout makes it hold the last target (and the robot node's
own watchdog holds if the controller dies too). Every stamp is wall-clock ``time.time_ns()``: the
sim robot's states are restamped on the wall clock so the processes agree on time.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from dfmp.bus import BusConfig, Node, keys, spawn_process, stop_process
from dfmp.bus import process as bproc
from dfmp.clock import NS_PER_S, WallClock
from dfmp.deploy.controller import Controller, ControllerConfig, ControlStatus, action_dim
from dfmp.deploy.errors import DeployError
from dfmp.deploy.runner import AsyncRunner, ObservationBuffer, PolicyRunner, check_policy_fits, state_vector
from dfmp.deploy.scheduler import ChunkScheduler, SchedulerConfig, SwitchMode
from dfmp.messages import ActionChunk, ActionSpace, CameraFrame, JointState
from dfmp.rate import RateLoop

log = logging.getLogger("dfmp.deploy")
REAL_DRIVER = {"panda": "franka"}  # robot name -> registered real driver, where they differ


def try_realtime(priority: int = 10) -> bool:
    """Ask for SCHED_FIFO ``priority`` for the calling thread (what robot control loops run at); False
    when the OS refuses (no privilege, not Linux) — the loop then runs at normal priority."""
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (AttributeError, OSError, PermissionError):
        return False


def status_key(robot_id: str) -> str:
    """``dfmp/<rid>/controller/status``: the controller's status queryable (JSON reply)."""
    return f"{keys.ns(robot_id)}/controller/status"


# --------------------------------------------------------------------------- the sim robot


@dataclass(frozen=True)
class SimTaskScene:
    """Picklable recipe of the sim robot's world: the task's scene, reset with ``seed``."""

    robot: str = "ur5"
    task: str = "pick_place"
    seed: int = 0

    def make_task(self) -> Any:
        from dfmp.sim.tasks import make_task

        t = make_task(self.task, robot=self.robot)
        t.reset(self.seed)
        return t


def run_sim_robot_node(robot_id: str, scene: SimTaskScene, safety: Any = None, bus: BusConfig | None = None,
                       ready: Any = None) -> None:
    """Process entry point: the sim robot node (``dfmp.robots.node``) that also publishes its task's object state
    on ``dfmp/<rid>/objects`` with every state, stamped like it, so a checkpoint trained on robot + object
    state (``dfmp collect --sim``) sees what it saw in training."""
    from dfmp.robots.driver import SafeDriver
    from dfmp.robots.drivers.sim import SimDriver
    from dfmp.robots.node import RobotNode
    from dfmp.sim.tasks.base import object_names

    task = scene.make_task()
    names = object_names(task)
    robot = SafeDriver(SimDriver(task.world, spec=task.robot, clock=WallClock()), safety)  # processes share the wall clock
    with robot, Node("driver", kind="robot", robot_id=robot_id, config=bus) as node:
        pub = node.publisher(keys.objects(robot_id))
        zero = np.zeros(len(names))

        def objects(st: JointState) -> None:
            pub.put(JointState(st.stamp_ns, names, task.object_state(), zero, zero))

        adapter = RobotNode(robot, node, on_state=objects)
        if ready is not None:
            ready.set()
        adapter.spin()
    task.close()


# --------------------------------------------------------------------------- policy node


@dataclass(frozen=True)
class PolicyNodeConfig:
    """Policy node settings.

    Attributes:
        run_dir: the checkpoint (run folder).
        robot: the robot it drives (must match the checkpoint).
        hz: control rate [Hz]; chunks are spaced 1 / hz.
        switch: chunk switching; PREFIX asks the policy to continue the current plan.
        seed: sampling seed.
        device: torch device (None: CUDA when present).
        latency_margin_s: added to the measured inference latency when predicting when a chunk lands [s].
        threads: torch CPU threads (0: torch's choice).
        dtype: U-Net weight dtype, ``fp32`` / ``bf16`` / ``auto`` (see ``InferencePolicy.load``).
        compile: ``torch.compile`` the U-Net; the node compiles with one prediction before it reports ready.
    """

    run_dir: str
    robot: str = "ur5"
    hz: float = 30.0
    switch: SwitchMode = SwitchMode.PREFIX
    seed: int = 0
    device: str | None = None
    latency_margin_s: float = 0.01
    threads: int = 1
    dtype: str = "fp32"
    compile: bool = False


class PolicyService:
    """When to infer, and with which prefix: no I/O (the node feeds states and publishes chunks).

    A new inference starts once the newest observation is ``T_a`` steps past the one the last chunk
    answered (and none is running). The service mirrors the chunks it published in a scheduler, so
    its prefixes are the plan the controller is executing.
    """

    def __init__(self, worker: AsyncRunner, switch: SwitchMode = SwitchMode.PREFIX, latency_margin_s: float = 0.01) -> None:
        self.worker = worker
        self.runner = worker.runner
        s = self.runner.shapes
        self.T_a, self.T_p = int(s.T_a), int(s.T_p)
        self.dt_ns = self.runner.dt_ns
        self.buffer = ObservationBuffer(int(s.T_o), self.dt_ns, tuple(s.cameras))
        self.switch = SwitchMode(switch)
        self.mirror = ChunkScheduler(SchedulerConfig(mode=self.switch), int(s.action_dim))
        self.margin_ns = int(latency_margin_s * NS_PER_S)
        self.latency_ns = 0  # running estimate of one inference [ns]
        self._last_obs_ns: int | None = None

    def poll(self) -> ActionChunk | None:
        """The chunk that finished since the last call, if any."""
        res = self.worker.poll()
        if res is None:
            return None
        lat = int(res.latency_s * NS_PER_S)
        self.latency_ns = lat if self.latency_ns == 0 else int(0.8 * self.latency_ns + 0.2 * lat)
        self.mirror.add(res.chunk)
        return res.chunk

    def maybe_request(self, now_ns: int) -> bool:
        """Start an inference if it is time; True when one started."""
        if self.worker.busy:
            return False
        newest = self.buffer.latest_stamp_ns
        if newest is None or (self._last_obs_ns is not None and newest < self._last_obs_ns + self.T_a * self.dt_ns):
            return False
        window = self.buffer.window()
        if window is None:
            return False
        prefix = None
        if self.switch is SwitchMode.PREFIX and self.mirror.newest is not None:
            first = window.stamp_ns + self.runner.start_offset() * self.dt_ns
            until = max(now_ns, window.stamp_ns) + self.latency_ns + self.margin_ns
            self.mirror.action_at(now_ns)  # drop what has ended
            prefix = self.mirror.prefix_for(first, self.dt_ns, self.T_p, until)
        if not self.worker.submit(window, prefix):
            return False
        self._last_obs_ns = window.stamp_ns
        return True


class ObjectStates:
    """The newest task object state (``dfmp/<rid>/objects``) to append to each robot state: the policy
    observes ``[q, gripper, objects]`` as in lock-step eval. A message of the wrong length or with NaN is
    dropped and counted; a robot state older than any object state is skipped (counted) until one arrives."""

    def __init__(self, n: int) -> None:
        self.n = int(n)
        self._latest: tuple[int, np.ndarray] | None = None
        self.counters: dict[str, int] = {"objects": 0, "objects_dropped": 0, "states_without_objects": 0}

    def add(self, msg: JointState) -> None:
        pos = np.asarray(msg.position, np.float64)
        if pos.shape != (self.n,) or not np.all(np.isfinite(pos)):
            self.counters["objects_dropped"] += 1
            return
        self.counters["objects"] += 1
        if self._latest is None or msg.stamp_ns >= self._latest[0]:
            self._latest = (int(msg.stamp_ns), pos)

    def complete(self, robot_state: np.ndarray) -> np.ndarray | None:
        """(n_robot + n,) robot state with the newest object state, or None when there is none yet."""
        latest = self._latest
        if latest is None:
            self.counters["states_without_objects"] += 1
            return None
        return np.concatenate([robot_state, latest[1]])


def run_policy_node(robot_id: str, config: PolicyNodeConfig, bus: BusConfig | None = None, ready: Any = None) -> None:
    """Process entry point: load the checkpoint (refusing one that does not fit), then infer on a worker
    thread and publish chunks until SIGTERM."""
    import torch

    from dfmp.robots.spec import get_robot_spec
    from dfmp.train.inference import InferencePolicy

    if config.threads:
        torch.set_num_threads(config.threads)
    spec = get_robot_spec(config.robot)
    policy = InferencePolicy.load(config.run_dir, device=config.device, dtype=config.dtype, compile=config.compile)
    space = ActionSpace[(policy.action_space or "joint").upper()]
    n_robot = spec.n_joints + spec.n_arms
    n_objects = int(policy.shapes.obs_dim) - n_robot  # > 0: the checkpoint also observes the task's objects
    check_policy_fits(policy, config.robot, space, action_dim(spec, space),
                      obs_dim=None if policy.shapes.cameras or n_objects > 0 else n_robot)
    if config.compile:
        policy.warm_up()  # compiles now (seconds to a minute), not on the first live observation
    runner = PolicyRunner(policy, int(round(NS_PER_S / config.hz)), space, seed=config.seed)
    clock = WallClock()
    with Node("policy", kind="policy", robot_id=robot_id, config=bus) as node, AsyncRunner(runner) as worker:
        svc = PolicyService(worker, config.switch, config.latency_margin_s)
        objects = ObjectStates(n_objects) if n_objects > 0 else None

        def on_state(js: JointState) -> None:
            state = state_vector(js)
            if objects is not None:
                state = objects.complete(state)
                if state is None:
                    return
            svc.buffer.add_state(js.stamp_ns, state)

        if objects is not None:
            node.subscribe(keys.objects(robot_id), JointState, objects.add)
        node.subscribe(keys.state(robot_id), JointState, on_state)
        for cam in policy.shapes.cameras:
            node.subscribe(keys.camera(robot_id, cam), CameraFrame,
                           lambda f, c=cam: svc.buffer.add_image(c, f.stamp_ns, f.to_rgb()))
        pub = node.publisher(keys.chunk(robot_id), reliable=True)
        if ready is not None:
            ready.set()
        loop = RateLoop(config.hz * 4, clock)  # poll 4x per control step: a chunk goes out within ~8 ms
        while not node.stopping:
            loop.sleep()
            chunk = svc.poll()
            if chunk is not None:
                pub.put(chunk)
            svc.maybe_request(clock.now_ns())
        log.info("policy %s: %d chunks, inference p50 %.1f ms", robot_id, runner.counters["chunks"],
                 float(np.median(runner.latencies_s)) * 1e3 if runner.latencies_s else 0.0)


# --------------------------------------------------------------------------- controller node


@dataclass(frozen=True)
class ControllerNodeConfig:
    """Controller node settings: robot, rate [Hz], action space, switching, chunk timeout [s], and whether
    to ask the OS for real-time (SCHED_FIFO) scheduling of the control loop."""

    robot: str = "ur5"
    hz: float = 30.0
    action_space: ActionSpace = ActionSpace.JOINT
    switch: SwitchMode = SwitchMode.PREFIX
    chunk_timeout_s: float = 0.5
    realtime: bool = True


class ControllerService:
    """The controller plus what the node reports about it (no I/O): newest state slot, policy liveliness,
    status transitions, latency samples."""

    def __init__(self, controller: Controller, loop: RateLoop) -> None:
        self.controller = controller
        self.loop = loop
        self.state: JointState | None = None
        self.policy_alive = False
        self.last: Any = None
        self.commands = 0
        self.latencies_ms: deque[float] = deque(maxlen=10_000)
        self.transitions: list[tuple[int, str, str]] = []
        self.realtime = False

    def on_policy(self, who: tuple[str, str, str], alive: bool) -> None:
        self.policy_alive = alive

    def cycle(self, now_ns: int, report: Any) -> Any:
        st = self.state
        if st is None:
            return None
        out = self.controller.step(now_ns, st, report)
        if self.last is None or out.status is not self.last.status:
            self.transitions.append((now_ns, out.status.value, out.reason))
            log.info("controller: %s %s", out.status.value, out.reason)
        self.last = out
        if out.command is not None:
            self.commands += 1
        if out.new_chunk:
            self.latencies_ms.append(out.latency_ns / 1e6)
        return out

    def status(self) -> dict[str, Any]:
        s = self.loop.stats()
        last = self.last
        lat = list(self.latencies_ms)
        return {
            "status": last.status.value if last is not None else ControlStatus.WAITING.value,
            "reason": last.reason if last is not None else "no state received yet",
            "policy_alive": self.policy_alive,
            "realtime": self.realtime,
            "commands": self.commands,
            "counters": dict(self.controller.counters),
            "rate": {"hz": s.hz, "cycles": s.cycles, "overruns": s.overruns, "skipped": s.skipped,
                     "jitter_p50_ms": s.jitter_p50_ms, "jitter_p99_ms": s.jitter_p99_ms, "jitter_max_ms": s.jitter_max_ms},
            "obs_to_command_ms_p50": float(np.median(lat)) if lat else None,
            "obs_to_command_ms_p99": float(np.percentile(lat, 99)) if lat else None,
            "last_command": None if last is None or last.command is None else last.command.position.tolist(),
            "transitions": [list(t) for t in self.transitions[-20:]],
        }


def run_controller_node(robot_id: str, config: ControllerNodeConfig, bus: BusConfig | None = None, ready: Any = None) -> None:
    """Process entry point: the 30 Hz controller between the policy's chunks and the robot's commands."""
    from dfmp.robots.spec import get_robot_spec

    spec = get_robot_spec(config.robot)
    clock = WallClock()
    ctrl = Controller(spec, ControllerConfig(hz=config.hz, action_space=config.action_space,
                                             chunk_timeout_s=config.chunk_timeout_s,
                                             scheduler=SchedulerConfig(mode=config.switch)))
    loop = RateLoop(config.hz, clock)
    svc = ControllerService(ctrl, loop)
    lock = threading.Lock()

    def on_state(js: JointState) -> None:
        svc.state = js

    def on_status(_payload: bytes) -> bytes:
        with lock:
            return json.dumps(svc.status()).encode()

    with Node("controller", kind="controller", robot_id=robot_id, config=bus) as node:
        node.subscribe(keys.state(robot_id), JointState, on_state)
        node.subscribe(keys.chunk(robot_id), ActionChunk, lambda c: ctrl.on_chunk(c, clock.now_ns()))
        node.watch_nodes(keys.nodes_of(robot_id, "policy"), svc.on_policy)
        node.queryable(status_key(robot_id), on_status)
        from dfmp.robots.lease import CommandLease

        pub = CommandLease(node, robot_id, holder="controller (deploy)")  # commands only under the robot's lease
        svc.realtime = config.realtime and try_realtime()
        if ready is not None:
            ready.set()
        while not node.stopping:
            report = loop.sleep()
            with lock:
                out = svc.cycle(clock.now_ns(), report)
            if out is not None and out.command is not None:
                pub.put(out.command)
        log.info("controller %s: %s", robot_id, loop.stats())


# --------------------------------------------------------------------------- launch


@dataclass
class Deployment:
    """The spawned processes of one deployment (robot, policy, controller)."""

    robot_id: str
    processes: dict[str, Any]

    def alive(self) -> dict[str, bool]:
        return {k: p.is_alive() for k, p in self.processes.items()}

    def stop(self, name: str | None = None) -> None:
        """Stop one process (SIGTERM, then SIGKILL) or all of them, controller and policy first."""
        names = [name] if name is not None else [n for n in ("controller", "policy", "robot") if n in self.processes]
        for n in names:
            stop_process(self.processes[n])


def launch(
    robot_id: str,
    run_dir: str | Path,
    robot: str = "ur5",
    sim_task: str | None = "pick_place",
    host: str | None = None,
    hz: float = 30.0,
    switch: SwitchMode = SwitchMode.PREFIX,
    seed: int = 0,
    chunk_timeout_s: float = 0.5,
    watchdog_timeout_s: float = 0.25,
    device: str | None = None,
    bus: BusConfig | None = None,
    ready_timeout_s: float = 120.0,
    dtype: str = "fp32",
    compile: bool = False,
) -> Deployment:
    """Spawn robot node (sim task scene, or the real driver at ``host``), policy node and controller node.

    Returns once all three serve the bus; raises :class:`DeployError` (after stopping what started)
    when one does not come up within ``ready_timeout_s``.
    """
    from dfmp.robots.lease import check_free
    from dfmp.robots.node import DriverFactory, run_robot_node
    from dfmp.robots.safety import SafetyConfig
    from dfmp.robots.spec import get_robot_spec
    from dfmp.train import checkpoint as ckpt

    cfg = ckpt.load_config(run_dir)  # a missing, malformed or unfitting run fails here, before any process starts
    check_free(robot_id, bus)  # a robot another commander holds: refused, naming it
    space_name = (cfg.get("action_space") or "joint").upper()
    if space_name not in ActionSpace.__members__:
        raise DeployError(f"checkpoint action space {space_name.lower()!r} is unknown")
    spec = get_robot_spec(robot)
    info = SimpleNamespace(robot=cfg.get("robot"), action_space=cfg.get("action_space"), shapes=SimpleNamespace(**cfg["shapes"]))
    live_obs = spec.n_joints + spec.n_arms
    check_policy_fits(info, robot, ActionSpace[space_name], action_dim(spec, ActionSpace[space_name]))
    sim_obs = live_obs
    if sim_task is not None:
        from dfmp.sim.tasks import make_task

        t = make_task(sim_task, robot=robot)
        sim_obs = t.obs_dim  # the sim robot node also publishes the task's object state
        t.close()
    obs_dim = int(info.shapes.obs_dim)
    if not info.shapes.cameras and obs_dim != live_obs and not (sim_task is not None and obs_dim == sim_obs):
        where = (f"the sim {robot} with task {sim_task!r} publishes {sim_obs} (joints + gripper + object state)"
                 if sim_task is not None else f"the real {robot} publishes {live_obs} (joints + gripper)")
        raise DeployError(
            f"the checkpoint observes a state of {obs_dim} values; {where}. Deploy it on the sim task it was "
            f"trained on (--sim --task), or a checkpoint trained on robot state and cameras on the real robot."
        )
    if sim_task is not None:
        robot_entry, source = run_sim_robot_node, SimTaskScene(robot, sim_task, seed)
    else:
        if not host:
            raise DeployError("a real robot needs --host (or pass --sim)")
        # the real backend of each robot (robots' registry names drivers, not robots): panda runs on "franka"
        robot_entry, source = run_robot_node, DriverFactory(REAL_DRIVER.get(robot, robot), {"host": host})
    readies = {n: bproc.event() for n in ("robot", "policy", "controller")}
    procs: dict[str, Any] = {}
    dep = Deployment(robot_id, procs)
    try:
        procs["robot"] = spawn_process(robot_entry, robot_id, source, safety=SafetyConfig(watchdog_timeout_s=watchdog_timeout_s),
                                       bus=bus, ready=readies["robot"], name=f"{robot_id}-robot")
        procs["controller"] = spawn_process(
            run_controller_node, robot_id,
            ControllerNodeConfig(robot, hz, ActionSpace[space_name], SwitchMode(switch), chunk_timeout_s),
            bus, readies["controller"], name=f"{robot_id}-controller")
        procs["policy"] = spawn_process(
            run_policy_node, robot_id, PolicyNodeConfig(str(run_dir), robot, hz, SwitchMode(switch), seed, device,
                                                     dtype=dtype, compile=compile),
            bus, readies["policy"], name=f"{robot_id}-policy")
        t_end = time.monotonic() + ready_timeout_s
        for n, ev in readies.items():
            while not ev.wait(0.2):
                if not procs[n].is_alive():
                    raise DeployError(f"the {n} process exited with code {procs[n].exitcode} before it was ready")
                if time.monotonic() > t_end:
                    raise DeployError(f"the {n} process was not ready within {ready_timeout_s:.0f} s")
    except BaseException:
        dep.stop()
        raise
    return dep
