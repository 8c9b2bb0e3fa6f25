"""The live deployment: policy node and controller node over Zenoh (thin adapters over the components),
and :func:`launch`, which starts robot (the sim node of :mod:`dfmp.sim.node`, or a real robot node),
policy and controller as separate spawned processes (``dfmp deploy``).

    robot node       (dfmp.sim.node / dfmp.robots.node)  dfmp/<rid>/state  JointState, 500 Hz  ← dfmp/<rid>/command
                                    dfmp/<rid>/objects    JointState (sim only: the task's object state, same stamp)
                                    dfmp/<rid>/camera/<c> CameraFrame (sim: the checkpoint's cameras at its size)
                                    dfmp/<rid>/episode/events  EpisodeEvent START (reset) / SUCCESS (sim)
    policy node      (here)         dfmp/<rid>/policy/chunk ActionChunk, every T_a steps (fewer when chunks land late), inferred on a worker thread
                                    dfmp/<rid>/policy/status  queryable -> JSON (waiting_for, streams, chunks)
    controller node  (here)         dfmp/<rid>/command    JointCommand, 30 Hz
                                    dfmp/<rid>/controller/status  queryable -> JSON (status, reason, policy_alive, timing)

The controller watches the policy's liveliness token, so a dead policy is told from a slow one; in
both cases no fresh chunk within the timeout makes it hold the last target (and the robot node's
own watchdog holds if the controller dies too). Every child dies with the launching process
(``dfmp.bus.spawn_process``). Every stamp is wall-clock ``time.time_ns()``.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from dfmp.bus import BusConfig, Node, keys, spawn_process, stop_process
from dfmp.bus import process as bproc
from dfmp.clock import NS_PER_S, WallClock
from dfmp.deploy.controller import FEEDFORWARD_GAP_S, Controller, ControllerConfig, ControlStatus, action_dim
from dfmp.deploy.errors import DeployError
from dfmp.deploy.runner import AsyncRunner, ObservationBuffer, PolicyRunner, check_policy_fits, state_vector
from dfmp.deploy.scheduler import (
    ChunkScheduler,
    SchedulerConfig,
    SwitchMode,
    request_period_steps,
    resolve_switch,
)
from dfmp.messages import ActionChunk, ActionSpace, CameraFrame, EpisodeEvent, EpisodeEventKind, JointState
from dfmp.rate import RateLoop

log = logging.getLogger("dfmp.deploy")


def try_realtime(priority: int = 10) -> bool:
    """Ask for SCHED_FIFO ``priority`` for the calling thread (what robot control loops run at); False
    when the OS refuses (no privilege, not Linux) — the loop then runs at normal priority."""
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (AttributeError, OSError, PermissionError):
        return False


status_key = keys.controller_status  # the controller's status queryable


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
        compile: ``torch.compile`` the U-Net (None: on for a CPU device, ``resolve_compile``); a compiled
            policy warms up (``InferencePolicy.warm_up``) before the node reports ready.
        stream_timeout_s: a needed stream silent this long is reported by name [s].
        sampling: sampling settings (``InferencePolicy.set_sampling``) as (key, value) pairs.
        blend_steps: the controller's switch blend [control steps] (``SchedulerConfig.blend_steps``), mirrored so
            that a prefix is the plan the controller executes.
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
    compile: bool | None = False
    stream_timeout_s: float = 3.0
    sampling: tuple[tuple[str, Any], ...] = ()
    blend_steps: int = 0


class PolicyService:
    """When to infer, and with which prefix: no I/O (the node feeds states and publishes chunks).

    A new inference starts once the newest observation is :func:`request_period_steps` (``T_a``, fewer when
    chunks land late) past the one the last chunk answered, and none is running. The service mirrors the
    chunks it published in a scheduler, so its prefixes are the plan the controller is executing; with a switch
    blend (``blend_steps``) the mirror is stepped at every :meth:`poll`, as the controller's scheduler is at every
    cycle, so that it eases each switch as the controller does.
    """

    def __init__(self, worker: AsyncRunner, switch: SwitchMode = SwitchMode.PREFIX, latency_margin_s: float = 0.01,
                 blend_steps: int = 0) -> None:
        self.worker = worker
        self.runner = worker.runner
        s = self.runner.shapes
        self.T_a, self.T_p = int(s.T_a), int(s.T_p)
        self.dt_ns = self.runner.dt_ns
        self.buffer = ObservationBuffer(int(s.T_o), self.dt_ns, tuple(s.cameras))
        self.switch = SwitchMode(switch)
        self.scheduler_config = SchedulerConfig(mode=self.switch, blend_steps=int(blend_steps))
        self.mirror = ChunkScheduler(self.scheduler_config, int(s.action_dim))
        self.margin_ns = int(latency_margin_s * NS_PER_S)
        self.latency_ns = 0  # running estimate of one inference [ns]
        self.delay_ns = 0  # running estimate of observation stamp -> chunk out [ns]
        self._last_obs_ns: int | None = None
        self._drop_next = False

    def restart(self) -> None:
        """A new episode: forget the observations and the mirrored plan (a running inference's chunk is dropped)."""
        self.buffer.clear()
        self.mirror = ChunkScheduler(self.scheduler_config, int(self.runner.shapes.action_dim))
        self._last_obs_ns = None
        self._drop_next = self.worker.busy

    def poll(self, now_ns: int) -> ActionChunk | None:
        """The chunk that finished since the last call, if any; ``now_ns`` (same clock as the stamps) updates
        the observation-to-chunk delay estimate (and steps the mirror when it blends)."""
        if self.scheduler_config.blend_steps and self.mirror.newest is not None:
            self.mirror.action_at(now_ns)
        res = self.worker.poll()
        if res is None:
            return None
        if self._drop_next:  # answered an observation of the episode before a restart
            self._drop_next = False
            return None
        lat = int(res.latency_s * NS_PER_S)
        self.latency_ns = lat if self.latency_ns == 0 else int(0.8 * self.latency_ns + 0.2 * lat)
        delay = max(0, int(now_ns) - int(res.chunk.stamp_ns))
        self.delay_ns = delay if self.delay_ns == 0 else int(0.8 * self.delay_ns + 0.2 * delay)
        self.mirror.add(res.chunk)
        return res.chunk

    @property
    def period_steps(self) -> int:
        """Steps between the observations of successive requests now (:func:`request_period_steps`)."""
        return request_period_steps(self.T_a, self.T_p, self.runner.start_offset(), self.delay_ns, self.margin_ns,
                                    self.dt_ns)

    def maybe_request(self, now_ns: int) -> bool:
        """Start an inference if it is time; True when one started."""
        if self.worker.busy:
            return False
        newest = self.buffer.latest_stamp_ns
        if newest is None or (self._last_obs_ns is not None
                              and newest < self._last_obs_ns + self.period_steps * self.dt_ns):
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


policy_status_key = keys.policy_status  # the policy node's status queryable


class StreamWatch:
    """Which of the streams a checkpoint needs have arrived, and which stopped: a stream is *missing*
    when nothing came within ``timeout_s`` of the start, or for ``timeout_s`` since its last message.

    Times are passed in [ns] (the node passes the wall clock), so the logic is tested without sleeping.
    """

    def __init__(self, streams: tuple[str, ...], start_ns: int, timeout_s: float = 3.0) -> None:
        if not timeout_s > 0:
            raise DeployError(f"stream timeout must be > 0 s, got {timeout_s!r}")
        self.streams, self.start_ns, self.timeout_ns = tuple(streams), int(start_ns), int(timeout_s * NS_PER_S)
        self.last_ns: dict[str, int | None] = {n: None for n in self.streams}
        self.counts: dict[str, int] = dict.fromkeys(self.streams, 0)
        self._reported: set[str] = set()

    def seen(self, stream: str, now_ns: int) -> None:
        self.last_ns[stream] = int(now_ns)
        self.counts[stream] += 1

    def missing(self, now_ns: int) -> list[str]:
        """Streams not arrived within the timeout, or silent for it, in declaration order."""
        out = []
        for n in self.streams:
            last = self.last_ns[n]
            if now_ns - (self.start_ns if last is None else last) > self.timeout_ns:
                out.append(n)
        return out

    def newly_missing(self, now_ns: int) -> tuple[list[str], list[str]]:
        """(streams that went missing since the last call, streams that came back)."""
        now = set(self.missing(now_ns))
        gone, back = sorted(now - self._reported), sorted(self._reported - now)
        self._reported = now
        return gone, back

    def status(self, now_ns: int) -> dict[str, Any]:
        return {"waiting_for": self.missing(now_ns),
                "streams": {n: {"count": self.counts[n],
                                "age_s": None if self.last_ns[n] is None else (now_ns - self.last_ns[n]) / NS_PER_S}
                            for n in self.streams}}


def _fit_image(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """``rgb`` at (H, W) = ``hw``: resized as export resized the training images (cv2 INTER_AREA)."""
    h, w = hw
    if rgb.shape[:2] == (h, w):
        return rgb
    import cv2

    return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)


def run_policy_node(robot_id: str, config: PolicyNodeConfig, bus: BusConfig | None = None, ready: Any = None) -> None:
    """Process entry point: load the checkpoint (refusing one that does not fit), then infer on a worker
    thread and publish chunks until SIGTERM.

    It needs one stream per checkpoint feature (``state``, ``objects``, ``camera/<name>``); one that has not
    arrived within ``stream_timeout_s``, or stops for that long, is logged by name and listed under
    ``waiting_for`` in ``dfmp/<rid>/policy/status``. A sim episode START (``episode/events``) clears the
    observation window, so no window mixes two episodes.
    """
    import torch

    from dfmp.deploy.features import checkpoint_features, stream_key_of
    from dfmp.robots.spec import get_robot_spec
    from dfmp.train.inference import InferencePolicy

    if config.threads:
        torch.set_num_threads(config.threads)
    spec = get_robot_spec(config.robot)
    policy = InferencePolicy.load(config.run_dir, device=config.device, dtype=config.dtype, compile=config.compile)
    policy.set_sampling(dict(config.sampling))
    features = checkpoint_features(policy.config, spec)
    space = ActionSpace[(policy.action_space or "joint").upper()]
    objects_f = [f for f in features if f.source == "object_state"]
    n_objects = objects_f[0].shape[0] if objects_f else 0
    check_policy_fits(policy, config.robot, space, action_dim(spec, space),
                      obs_dim=spec.n_joints + spec.n_arms + n_objects)
    if policy.compiled:  # compile now (seconds to minutes), with the live sampling settings, not on the first observation
        log.info("policy %s: warmed up (%s, compiled) in %.1f s", robot_id, policy.dtype, policy.warm_up())
    runner = PolicyRunner(policy, int(round(NS_PER_S / config.hz)), space, seed=config.seed)
    clock = WallClock()
    image_hw = tuple(policy.shapes.image_size)
    with Node("policy", kind="policy", robot_id=robot_id, config=bus) as node, AsyncRunner(runner) as worker:
        svc = PolicyService(worker, config.switch, config.latency_margin_s, config.blend_steps)
        objects = ObjectStates(n_objects) if n_objects > 0 else None
        watch = StreamWatch(tuple(dict.fromkeys(stream_key_of(f) for f in features)), clock.now_ns(), config.stream_timeout_s)
        lock = threading.Lock()

        def on_state(js: JointState) -> None:
            watch.seen("state", clock.now_ns())
            state = state_vector(js)
            if objects is not None:
                state = objects.complete(state)
                if state is None:
                    return
            svc.buffer.add_state(js.stamp_ns, state)

        def on_objects(js: JointState) -> None:
            watch.seen("objects", clock.now_ns())
            objects.add(js)

        def on_frame(cam: str, f: CameraFrame) -> None:
            watch.seen(f"camera/{cam}", clock.now_ns())
            svc.buffer.add_image(cam, f.stamp_ns, _fit_image(f.to_rgb(), image_hw))

        def on_event(ev: EpisodeEvent) -> None:
            if ev.kind is EpisodeEventKind.START:
                with lock:
                    svc.restart()

        def on_status(_payload: bytes) -> bytes:
            return json.dumps({**watch.status(clock.now_ns()), "chunks": runner.counters["chunks"],
                               "features": [f.name for f in features]}).encode()

        if objects is not None:
            node.subscribe(keys.objects(robot_id), JointState, on_objects)
        node.subscribe(keys.state(robot_id), JointState, on_state)
        for cam in policy.shapes.cameras:
            node.subscribe(keys.camera(robot_id, cam), CameraFrame, lambda f, c=cam: on_frame(c, f))
        node.subscribe(keys.episode_events(robot_id), EpisodeEvent, on_event)
        node.queryable(policy_status_key(robot_id), on_status)
        pub = node.publisher(keys.chunk(robot_id), reliable=True)
        if ready is not None:
            ready.set()
        loop = RateLoop(config.hz * 4, clock)  # poll 4x per control step: a chunk goes out within ~8 ms
        while not node.stopping:
            loop.sleep()
            now = clock.now_ns()
            gone, back = watch.newly_missing(now)
            for n in gone:
                log.warning("policy %s: no %s stream for %.1f s (the checkpoint needs it)", robot_id, n, config.stream_timeout_s)
            for n in back:
                log.info("policy %s: the %s stream is back", robot_id, n)
            with lock:
                chunk = svc.poll(now)
                if chunk is not None:
                    pub.put(chunk)
                svc.maybe_request(now)
        log.info("policy %s: %d chunks, inference p50 %.1f ms", robot_id, runner.counters["chunks"],
                 float(np.median(runner.latencies_s)) * 1e3 if runner.latencies_s else 0.0)


# --------------------------------------------------------------------------- controller node


@dataclass(frozen=True)
class ControllerNodeConfig:
    """Controller node settings: robot, rate [Hz], action space, switching, chunk timeout [s], whether
    to ask the OS for real-time (SCHED_FIFO) scheduling of the control loop, and the switch blend [control steps]."""

    robot: str = "ur5"
    hz: float = 30.0
    action_space: ActionSpace = ActionSpace.JOINT
    switch: SwitchMode = SwitchMode.PREFIX
    chunk_timeout_s: float = 0.5
    realtime: bool = True
    blend_steps: int = 0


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
                                             scheduler=SchedulerConfig(mode=config.switch, blend_steps=config.blend_steps)))
    ctrl.prepare()  # the EE IK built and warm before the first cycle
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
        node.subscribe(keys.episode_events(robot_id), EpisodeEvent,  # a sim reset: drop the old episode's plan
                       lambda e: ctrl.reset() if e.kind is EpisodeEventKind.START else None)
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
    """The spawned processes of one deployment (robot, camera nodes, policy, controller)."""

    robot_id: str
    processes: dict[str, Any]
    switch: SwitchMode = SwitchMode.REPLACE  # the chunk switching in effect (resolve_switch)

    def alive(self) -> dict[str, bool]:
        return {k: p.is_alive() for k, p in self.processes.items()}

    def died(self, stopping: bool = False) -> list[str]:
        """The processes that are gone. With ``stopping`` (this process was asked to stop: Ctrl-C in a terminal
        reaches the whole process group, so the children may leave before this one looks), one that left
        cleanly (exit 0, interrupted by that SIGINT: :data:`~dfmp.bus.process.EXIT_INTERRUPTED`, or killed by
        SIGINT/SIGTERM) is stopped, not died; a crash still counts."""
        clean = (0, bproc.EXIT_INTERRUPTED, -signal.SIGINT, -signal.SIGTERM)
        return [k for k, p in self.processes.items() if not p.is_alive() and not (stopping and p.exitcode in clean)]

    def stop(self, name: str | None = None) -> None:
        """Stop one process (SIGTERM, then SIGKILL) or all of them: controller and policy first, the robot last."""
        names = [name] if name is not None else [n for n in ("controller", "policy", *self.processes, "robot") if n in self.processes]
        names = list(dict.fromkeys(names))
        for n in names:
            stop_process(self.processes[n])


READY_TIMEOUT_S = 120.0
"""How long :func:`launch` waits for every process to serve the bus [s]."""
COMPILE_READY_TIMEOUT_S = 900.0
"""The same when the policy compiles before it reports ready [s]: a cold compile of the small CPU network took
3 min on the shared 2-core machine (12 s with the compiler's on-disk cache warm)."""


def launch(
    robot_id: str,
    run_dir: str | Path,
    robot: str = "ur5",
    sim_task: str | None = "pick_place",
    host: str | dict[str, str] | None = None,
    hz: float = 30.0,
    switch: SwitchMode | str | None = None,
    seed: int = 0,
    chunk_timeout_s: float = 0.5,
    watchdog_timeout_s: float = 0.25,
    device: str | None = None,
    bus: BusConfig | None = None,
    ready_timeout_s: float | None = None,
    dtype: str = "fp32",
    compile: bool | None = False,
    stream_timeout_s: float = 3.0,
    sampling: dict[str, Any] | None = None,
    cameras: tuple[tuple[str, str], ...] = (),
    blend_steps: int = 0,
) -> Deployment:
    """Spawn robot node (the sim node of ``sim_task``, or the real driver at ``host``: one address, or
    ``{arm: address}`` for a robot of several arms), policy node and controller node.

    Before anything starts, the checkpoint's observation features are matched against what this graph
    will publish (:mod:`dfmp.deploy.features`): a mismatch raises :class:`DeployError` naming the missing
    feature and how to provide it. In sim the sim node renders the checkpoint's cameras at its size; a real
    robot's cameras are camera nodes (:mod:`dfmp.robots.cameras.node`) from ``cameras`` ((name, V4L2 index
    or video file), ...: ``dfmp collect``'s ``--camera NAME=SOURCE``), publishing at ``hz``.
    Returns once all three serve the bus; raises :class:`DeployError` (after stopping what started)
    when one does not come up within ``ready_timeout_s`` (None: :data:`READY_TIMEOUT_S`, or
    :data:`COMPILE_READY_TIMEOUT_S` when the policy compiles: ``compile`` True, or None on a CPU device).

    ``switch`` None / ``"auto"``: prefix for a policy that can continue a plan, else replace
    (:func:`~dfmp.deploy.scheduler.resolve_switch`; ``Deployment.switch`` says which runs). ``blend_steps``: ease
    each switch over this many control steps (:class:`~dfmp.deploy.scheduler.SchedulerConfig`; 0: at once).
    """
    from dfmp.deploy.features import GraphStreams, check_features, checkpoint_features
    from dfmp.robots.lease import check_free
    from dfmp.robots.node import DriverFactory, run_robot_node
    from dfmp.robots.safety import SafetyConfig
    from dfmp.robots.spec import get_robot_spec
    from dfmp.train import checkpoint as ckpt
    from dfmp.train.policies import POLICIES

    cfg = ckpt.load_config(run_dir)  # a missing, malformed or unfitting run fails here, before any process starts
    policy_cls = POLICIES.get(cfg["policy"])
    switch = resolve_switch(switch, policy_cls.continues_plans(cfg["policy_config"], cfg["shapes"]), cfg["policy"],
                            policy_cls.PREFIX_BY_DEFAULT)
    log.info("chunk switching: %s", switch.value)
    SchedulerConfig(mode=switch, blend_steps=blend_steps)  # a bad blend is refused before any process starts
    check_free(robot_id, bus)  # a robot another commander holds: refused, naming it
    space_name = (cfg.get("action_space") or "joint").upper()
    if space_name not in ActionSpace.__members__:
        raise DeployError(f"checkpoint action space {space_name.lower()!r} is unknown")
    spec = get_robot_spec(robot)
    info = SimpleNamespace(robot=cfg.get("robot"), action_space=cfg.get("action_space"), shapes=SimpleNamespace(**cfg["shapes"]))
    check_policy_fits(info, robot, ActionSpace[space_name], action_dim(spec, ActionSpace[space_name]))
    if sim_task is not None and cameras:
        raise DeployError("--camera is for a real robot; with --sim the sim node renders the checkpoint's cameras")
    features = checkpoint_features(cfg, spec)
    check_features(features, GraphStreams.of(spec, sim_task, tuple(n for n, _ in cameras)))
    check_sampling(sampling or {})
    cams = tuple(cfg["shapes"].get("cameras", ()))
    if ready_timeout_s is None:
        from dfmp.train.inference import inference_device, resolve_compile

        ready_timeout_s = COMPILE_READY_TIMEOUT_S if resolve_compile(compile, inference_device(device)) else READY_TIMEOUT_S
    if sim_task is not None:
        from dfmp.sim.node import SimNodeConfig, run_sim_node

        hw = tuple(int(x) for x in cfg["shapes"].get("image_size", (96, 96)))
        robot_entry, robot_args = run_sim_node, (SimNodeConfig(
            robot_id, robot, sim_task, seed, cameras=cams, image_hw=hw, camera_hz=hz,
            watchdog_timeout_s=watchdog_timeout_s, feedforward_gap_s=FEEDFORWARD_GAP_S, name="driver"),)
        robot_kwargs: dict[str, Any] = {}
    else:
        if not host:
            raise DeployError("a real robot needs --host (or pass --sim)")
        # a robot's real backend is the driver registered under its name (panda: an alias of franka)
        robot_entry, robot_args = run_robot_node, (robot_id, DriverFactory(robot, {"host": host}))
        robot_kwargs = {"safety": SafetyConfig(watchdog_timeout_s=watchdog_timeout_s, feedforward_gap_s=FEEDFORWARD_GAP_S)}
    from dfmp.robots.cameras.node import CameraNodeConfig, run_camera_node

    camera_nodes = {f"camera-{n}": CameraNodeConfig(robot_id, n, src, hz) for n, src in cameras}
    readies = {n: bproc.event() for n in ("robot", *camera_nodes, "policy", "controller")}
    procs: dict[str, Any] = {}
    dep = Deployment(robot_id, procs, switch)
    try:
        procs["robot"] = spawn_process(robot_entry, *robot_args, bus=bus, ready=readies["robot"], name=f"{robot_id}-robot",
                                       **robot_kwargs)
        for n, c in camera_nodes.items():
            procs[n] = spawn_process(run_camera_node, c, bus=bus, ready=readies[n], name=f"{robot_id}-{n}")
        procs["controller"] = spawn_process(
            run_controller_node, robot_id,
            ControllerNodeConfig(robot, hz, ActionSpace[space_name], SwitchMode(switch), chunk_timeout_s,
                                 blend_steps=blend_steps),
            bus=bus, ready=readies["controller"], name=f"{robot_id}-controller")
        procs["policy"] = spawn_process(
            run_policy_node, robot_id, PolicyNodeConfig(str(run_dir), robot, hz, SwitchMode(switch), seed, device,
                                                     dtype=dtype, compile=compile, stream_timeout_s=stream_timeout_s,
                                                     sampling=tuple(sorted((sampling or {}).items())),
                                                     blend_steps=blend_steps),
            bus=bus, ready=readies["policy"], name=f"{robot_id}-policy")
        bproc.wait_ready({n: procs[n] for n in readies}, readies, ready_timeout_s, DeployError)
    except BaseException:
        dep.stop()
        raise
    return dep


def check_sampling(options: dict[str, Any]) -> None:
    """Refuse non-finite numeric sampling settings (a NaN temperature freezes the robot) before spawning."""
    from dfmp.train.inference import check_finite_settings

    check_finite_settings(options)
