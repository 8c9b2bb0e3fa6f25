"""Live collection over Zenoh: separate processes on the wall clock (``dfmp collect`` without ``--fast``).

    sim node      (robot)    SafeDriver(SimDriver(task world)) at 500 Hz: state, ee_pose, objects,
                             cameras render at camera_hz (RateDivider); serves ``collect/reset`` (seed)
      or robot node (robot)  a real driver (``dfmp.robots.node.run_robot_node``: ur5, franka, kinematic)
    camera nodes  (camera)   OpenCV devices or files (real robots; sim cameras render in the sim node)
    leader node   (leader)   gello or scripted (its own copy of the task, reset to the same seed)
                             -> ``leader`` (JointCommand, source ``leader:<name>``); ``collect/leader``
    teleop node   (teleop)   TeleopBridge: leader + state -> ``command``; ``collect/teleop`` pause|resume
    this process  (recorder) subscribes to everything into a QueuedRecorder; episode control from
                             the terminal (n keep, d discard, q stop) or the ``episode/<verb>`` queryables

Every stamp is wall time (``time.time_ns``), so streams from different processes line up.
Private control keys live under ``dfmp/<rid>/collect/*``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from dfmp.bus import BusConfig, Node, RpcError, keys
from dfmp.clock import NS_PER_S, WallClock
from dfmp.collect.errors import CollectError, LeaderError
from dfmp.messages import (
    CameraFrame,
    EndEffectorPose,
    EpisodeEvent,
    EpisodeEventKind,
    JointCommand,
    JointState,
)
from dfmp.robots.lease import CommandLease, LeaseTable, serve_lease

log = logging.getLogger("dfmp.collect.live")


def control_key(rid: str, verb: str) -> str:
    """Private control keys of a live collection: ``dfmp/<rid>/collect/<verb>``."""
    return f"{keys.ns(rid)}/collect/{keys.check_id(verb, 'verb')}"


# ---------------------------------------------------------------------------- processes


def run_sim_node(robot: str, task_name: str, cameras: tuple[str, ...], image_hw: tuple[int, int], camera_hz: float, obs_hz: float, bus: BusConfig | None, ready: Any = None) -> None:
    """Process: the sim robot with its task, on the bus (see the module docstring)."""
    from dfmp.collect.cameras import SimCamera
    from dfmp.rate import RateDivider, RateLoop
    from dfmp.robots.driver import SafeDriver
    from dfmp.robots.drivers.sim import SimDriver
    from dfmp.robots.node import RobotNode
    from dfmp.sim.tasks import make_task
    from dfmp.sim.tasks.base import object_names

    task = make_task(task_name, robot=robot, cameras=cameras, image_size=image_hw)
    drv = SafeDriver(SimDriver(task.world, clock=WallClock()))  # wall-clock stamps: shared between processes
    pending: dict[str, Any] = {}
    lock = threading.Lock()
    done = threading.Event()
    obj_names = object_names(task)
    with drv, Node("sim", kind="robot", robot_id=robot, config=bus) as node:
        adapter = RobotNode(drv, node)
        ee_pub = node.publisher(keys.ee_pose(robot))
        obj_pub = node.publisher(keys.objects(robot))
        cam_pubs = {c: node.publisher(keys.camera(robot, c)) for c in cameras}
        cams = {c: SimCamera(c, (lambda c=c: task.world.render(c, image_hw)), clock=WallClock()) for c in cameras}
        frames = tuple(a.ee_frame for a in task.robot.arms)

        def on_reset(payload: bytes) -> bytes:
            req = json.loads(payload or b"{}")
            with lock:
                pending["reset"] = int(req.get("seed", 0))
                done.clear()
            if not done.wait(10.0):
                raise CollectError("sim reset timed out")
            return json.dumps({"q": task.world.q().tolist()}).encode()

        def on_status(payload: bytes) -> bytes:
            return json.dumps({"success": bool(task.success()), "mode": task.mode()}).encode()

        node.queryable(control_key(robot, "reset"), on_reset)
        node.queryable(control_key(robot, "status"), on_status)
        if ready is not None:
            ready.set()
        loop = RateLoop(drv.rate_hz, WallClock())
        cam_tick, obs_tick = RateDivider(camera_hz, drv.rate_hz), RateDivider(obs_hz, drv.rate_hz)
        dt_ns = round(1e9 / drv.rate_hz)
        t0, cycles = time.perf_counter_ns(), 0
        while not node.stopping:
            loop.sleep()
            with lock:
                seed = pending.pop("reset", None)
            if seed is not None:
                task.reset(seed)
                drv.connect()  # re-seat interpolator and safety on the reset pose
                t0, cycles = time.perf_counter_ns(), 0
                done.set()
            # keep sim time locked to wall time: a late wake-up runs the missed cycles (at most 8)
            due = (time.perf_counter_ns() - t0) // dt_ns + 1
            for _ in range(min(8, max(1, due - cycles))):
                adapter.cycle()
                cycles += 1
            if due - cycles > 8:
                t0 += (due - cycles) * dt_ns  # too far behind: drop the backlog instead of bursting
            k = adapter.cycles
            if obs_tick.due(k):
                t = time.time_ns()
                ee_pub.put(EndEffectorPose(t, frames, task.world.ee_pose()))
                obj = task.object_state()
                z = np.zeros(len(obj))
                obj_pub.put(JointState(t, obj_names, obj, z, z))
            if cam_tick.due(k):
                for c, cam in cams.items():
                    f = cam.grab()
                    if f is not None:
                        cam_pubs[c].put(f)
    task.close()


def run_leader_node(robot: str, leader: str, leader_kwargs: dict, rate_hz: float, bus: BusConfig | None, ready: Any = None) -> None:
    """Process: read a leader at ``rate_hz`` and publish its readings on ``leader``.

    ``scripted``: ``leader_kwargs = {"task": name}``; ``collect/leader`` with ``{"seed": s}``
    rebuilds the expert for that episode (same placement as the sim node) and replies its duration.
    Until then, and for ``gello`` always, readings stream continuously.
    """
    from dfmp.collect.leaders import make_leader
    from dfmp.rate import RateLoop

    state: dict[str, Any] = {"active": leader != "scripted"}
    lock = threading.Lock()
    task = None
    if leader == "scripted":
        from dfmp.collect.leaders.scripted import ScriptedLeader
        from dfmp.sim.tasks import make_task

        task = make_task(leader_kwargs["task"], robot=robot)
        lead = ScriptedLeader(task.expert(np.random.default_rng(0)), n_joints=task.robot.n_joints, n_grippers=task.robot.n_arms)
    else:
        lead = make_leader(leader, **leader_kwargs)
    with lead, Node(leader, kind="leader", robot_id=robot, config=bus) as node:
        pub = node.publisher(keys.leader(robot))

        def on_episode(payload: bytes) -> bytes:
            req = json.loads(payload or b"{}")
            if task is None:
                return b"{}"
            seed = int(req.get("seed", 0))
            with lock:
                task.reset(seed)
                expert = task.expert(np.random.default_rng([seed, 1]))
                lead.reset(expert)
                state["active"] = True
            return json.dumps({"duration_s": float(getattr(expert, "duration_s", 0.0)), "mode": getattr(expert, "mode", None)}).encode()

        node.queryable(control_key(robot, "leader"), on_episode)
        if ready is not None:
            ready.set()
        loop = RateLoop(rate_hz, WallClock())
        source = f"leader:{leader}"
        while not node.stopping:
            loop.sleep()
            with lock:
                if not state["active"]:
                    continue
                try:
                    r = lead.read()
                except LeaderError as e:  # one failed bus read: skip the cycle, keep going
                    state["errors"] = state.get("errors", 0) + 1
                    log.warning("leader read failed (%d so far): %s", state["errors"], e)
                    continue
            pub.put(JointCommand(r.stamp_ns, r.q, r.gripper, source))


def run_camera_node(robot: str, name: str, source: str, fps: float, width: int, height: int, bus: BusConfig | None, ready: Any = None) -> None:
    """Process: an OpenCV camera (V4L2 index or file, files loop) published at ``fps`` on ``camera/<name>``."""
    from dfmp.collect.cameras import OpenCVCamera
    from dfmp.rate import RateLoop

    cam = OpenCVCamera(source, name=name, width=width or None, height=height or None, fps=fps, loop=not str(source).isdigit())
    with cam, Node(name, kind="camera", robot_id=robot, config=bus) as node:
        pub = node.publisher(keys.camera(robot, name))
        if ready is not None:
            ready.set()
        loop = RateLoop(fps, WallClock())
        while not node.stopping:
            loop.sleep()
            f = cam.grab()
            if f is not None:
                pub.put(f)


def run_teleop_node(robot: str, max_start_gap_rad: float, ramp_speed_rad_s: float, bus: BusConfig | None, ready: Any = None, start_active: bool = False) -> None:
    """Process: the teleop bridge between ``leader`` and ``state`` -> ``command``.

    ``collect/teleop`` with ``pause`` stops commanding; ``resume`` re-checks the alignment and ramps.
    Refusals are logged (once a second) with the joints and gaps. A non-finite leader sample is
    dropped and counted (``rejected`` in the status reply); the bridge carries on with the next.
    """
    from dfmp.collect.teleop import TeleopBridge, TeleopConfig, TeleopPhase

    bridge = TeleopBridge(TeleopConfig(max_start_gap_rad=max_start_gap_rad, ramp_speed_rad_s=ramp_speed_rad_s))
    st: dict[str, Any] = {"q": None, "active": start_active, "last_warn": 0.0, "phase": "paused", "message": ""}
    lock = threading.Lock()
    with Node("teleop", kind="teleop", robot_id=robot, config=bus) as node:
        pub = CommandLease(node, robot, holder="teleop (collect)")  # commands only under the robot's lease

        def on_state(msg: JointState) -> None:
            st["q"] = msg.position

        def on_leader(msg: JointCommand) -> None:
            q = st["q"]
            with lock:
                if not st["active"] or q is None or q.shape != msg.position.shape:
                    return
                out = bridge.step_sample(msg.stamp_ns, msg.position, msg.gripper, q)
                if out is not None:
                    st["phase"], st["message"] = out.phase.value, out.message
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
                return json.dumps({"phase": st["phase"], "message": st["message"], "rejected": bridge.rejected}).encode()

        node.subscribe(keys.state(robot), JointState, on_state)
        node.subscribe(keys.leader(robot), JointCommand, on_leader)
        node.queryable(control_key(robot, "teleop"), on_control)
        if ready is not None:
            ready.set()
        node.wait()


# ---------------------------------------------------------------------------- orchestration


class _Keys:
    """Single-key terminal control (n / d / q) when stdin is a TTY; otherwise nothing is read."""

    def __init__(self) -> None:
        import sys

        self.pressed: list[str] = []
        self._tty = sys.stdin.isatty()
        self._old = None
        if self._tty:
            import termios
            import tty

            self._old = termios.tcgetattr(sys.stdin.fileno())
            tty.setcbreak(sys.stdin.fileno())
            threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        import sys

        while True:
            ch = sys.stdin.read(1)
            if not ch:
                return
            self.pressed.append(ch.lower())

    def take(self) -> str | None:
        return self.pressed.pop(0) if self.pressed else None

    def close(self) -> None:
        if self._old is not None:
            import sys
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._old)


def backend_kwargs(driver: str, robot: str, kwargs: dict) -> dict:
    """``kwargs`` for the registered driver ``driver``, plus ``robot=<robot>`` when its constructor
    takes a robot name (the hardware-free ``kinematic`` backend does; ur5 and franka know their robot).

    Asks the registry entry itself (its constructor's signature), so no backend is special-cased by
    name here. Unknown names raise the registry's error listing the known backends.
    """
    import inspect

    from dfmp.robots.driver import DRIVERS

    out = dict(kwargs)
    if "robot" in inspect.signature(DRIVERS.get(driver)).parameters:
        out.setdefault("robot", robot)
    return out


def _wait_ready(procs: list, events: list, timeout_s: float) -> None:
    """Wait until every process set its ready event; fail fast (with its exit code) if one dies."""
    deadline = time.monotonic() + timeout_s
    for p, e in zip(procs, events, strict=True):
        while not e.wait(0.2):
            if not p.is_alive():
                raise CollectError(f"{p.name} exited with code {p.exitcode} before it was ready (its error is printed above)")
            if time.monotonic() > deadline:
                raise CollectError(f"{p.name} was not ready within {timeout_s:.0f} s")


def _ask(node: Node, key: str, payload: bytes = b"", timeout_s: float = 15.0) -> dict:
    """Query a control queryable and return its JSON reply; retries until one answers or ``timeout_s`` [s].

    Raises :class:`CollectError` when the handler fails (``RpcError``), Zenoh refuses the query
    (``zenoh.ZError``), the reply is not a JSON object, or nobody answers in time.
    """
    import zenoh

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            got = node.get(key, payload, timeout_s=min(5.0, timeout_s))
        except (RpcError, zenoh.ZError) as e:
            raise CollectError(f"{key}: {e}") from None
        if got:
            try:
                reply = json.loads(got[0] or b"{}")
            except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
                raise CollectError(f"{key}: the reply is not JSON ({e}): {bytes(got[0][:80])!r}") from None
            if not isinstance(reply, dict):
                raise CollectError(f"{key}: expected a JSON object, got {reply!r:.80}")
            return reply
        if time.monotonic() > deadline:
            raise CollectError(f"no answer from {key} (is the node running?)")
        time.sleep(0.2)


def run_live_collect(cfg: Any, bus: BusConfig | None = None, camera_hz: float = 30.0, settle_s: float = 1.0) -> Any:
    """Live ``dfmp collect`` (see the module docstring); returns a :class:`dfmp.collect.session.CollectReport`."""
    from rich.console import Console

    from dfmp.bus import process as bproc
    from dfmp.bus import spawn_process, stop_process
    from dfmp.collect.cameras import FrameGapCounter
    from dfmp.collect.export import DatasetWriter, ExportConfig, episode_arrays, episode_source
    from dfmp.collect.mcap_schemas import Stream
    from dfmp.collect.recorder import EpisodeFiles, EpisodeMetadata, EpisodeRecorder, QueuedRecorder
    from dfmp.collect.session import CollectReport
    from dfmp.robots.spec import get_robot_spec

    console = Console()
    rid = cfg.robot
    bus = bus or BusConfig.from_env()
    spec = get_robot_spec(rid)
    out = Path(cfg.out)
    files = EpisodeFiles(out / "episodes")
    if files.existing() and not cfg.resume:
        raise CollectError(f"{files.dir} already holds {len(files.existing())} episodes; pass --resume to add to them")
    leader_kwargs = {"task": cfg.task} if cfg.leader == "scripted" else {"config": rid, "port": cfg.port}
    calibration = ""
    if cfg.leader == "gello":
        from dfmp.collect.leaders.gello_config import GelloConfig

        calibration = GelloConfig.load(rid).to_json()
    if cfg.sim:
        robot_proc = (run_sim_node, (rid, cfg.task, tuple(cfg.cameras), tuple(cfg.image_hw), camera_hz, cfg.control_hz, bus), "dfmp-sim")
    else:
        from dfmp.robots.node import DriverFactory, run_robot_node

        factory = DriverFactory(cfg.driver or rid, backend_kwargs(cfg.driver or rid, rid, cfg.driver_kwargs))
        ee_every = max(1, round(spec.driver_hz / cfg.control_hz))
        robot_proc = (run_robot_node, (rid, factory, "driver", None, bus, 1, ee_every), "dfmp-robot")
    plan_procs = [
        robot_proc,
        (run_leader_node, (rid, cfg.leader, leader_kwargs, cfg.leader_hz, bus), "dfmp-leader"),
        (run_teleop_node, (rid, 0.8, 1.0, bus), "dfmp-teleop"),
    ]
    for name, src in cfg.camera_sources:
        plan_procs.append((run_camera_node, (rid, name, src, camera_hz, 0, 0, bus), f"dfmp-camera-{name}"))
    events = [bproc.event() for _ in plan_procs]
    procs = []
    for (fn, args, pname), ev in zip(plan_procs, events, strict=True):
        procs.append(spawn_process(fn, *args, name=pname, ready=ev))
    kept = failed = discarded = 0
    t_start = time.perf_counter()
    keys_in = _Keys()
    has_cameras = bool(cfg.cameras if cfg.sim else cfg.camera_sources)
    export_cfg = ExportConfig(control_hz=cfg.control_hz, image_hw=tuple(cfg.image_hw) if has_cameras else None)
    writer = DatasetWriter(out / "dataset.zarr", {"robot": rid, "task": cfg.task, "control_hz": cfg.control_hz, "joint_names": list(spec.joint_names), "n_arms": spec.n_arms})
    current: dict[str, Any] = {"rec": None, "gaps": None}
    control: list[str] = []
    try:
        _wait_ready(procs, events, 120.0)
        with Node("recorder", kind="recorder", robot_id=rid, config=bus) as node:

            def sink(stream: Stream | None):
                def cb(msg: Any) -> None:
                    rec = current["rec"]
                    if rec is not None:
                        if stream is Stream.CAMERA:
                            current["gaps"].update(msg)  # frames lost between camera and recorder
                        rec.submit(msg, stream, time.time_ns())

                return cb

            node.subscribe(keys.state(rid), JointState, sink(Stream.STATE))
            node.subscribe(keys.command(rid), JointCommand, sink(Stream.COMMAND))
            node.subscribe(keys.leader(rid), JointCommand, sink(Stream.LEADER))
            node.subscribe(keys.ee_pose(rid), EndEffectorPose, sink(Stream.EE_POSE))
            node.subscribe(keys.objects(rid), JointState, sink(Stream.OBJECTS))
            node.subscribe(keys.cameras(rid), CameraFrame, sink(Stream.CAMERA))
            for verb in ("keep", "discard", "stop"):
                node.queryable(keys.episode(rid, verb), lambda _p, v=verb: (control.append(v), b"{}")[1])
            attempts = 0
            while kept < cfg.episodes and not node.stopping:
                attempts += 1
                if attempts > 3 * cfg.episodes + 10:
                    raise CollectError(f"gave up after {attempts - 1} attempts: {kept} episodes kept")
                idx = files.next_index()
                seed = cfg.seed + idx
                _ask(node, control_key(rid, "teleop"), b"pause")
                if cfg.sim:
                    _ask(node, control_key(rid, "reset"), json.dumps({"seed": seed}).encode())
                plan = _ask(node, control_key(rid, "leader"), json.dumps({"seed": seed}).encode())
                limit_s = cfg.max_seconds or (float(plan["duration_s"]) + settle_s if plan.get("duration_s") else 60.0)
                meta = EpisodeMetadata(
                    robot=rid, task=cfg.task, episode=idx, control_hz=cfg.control_hz, leader=cfg.leader,
                    joint_names=spec.joint_names, n_arms=spec.n_arms, calibration=calibration,
                    rates_hz={"state": float(spec.driver_hz), "leader": cfg.leader_hz, **{f"camera/{c}": camera_hz for c in (cfg.cameras if cfg.sim else [n for n, _ in cfg.camera_sources])}},
                    extra={"seed": str(seed), "mode": "live", "backend": "sim" if cfg.sim else (cfg.driver or rid)},
                )
                path = files.path(idx)
                rec = QueuedRecorder(EpisodeRecorder(path, meta))
                rec.submit(EpisodeEvent(time.time_ns(), EpisodeEventKind.START, idx, f"seed={seed}"))
                current["gaps"] = FrameGapCounter()
                current["rec"] = rec
                _ask(node, control_key(rid, "teleop"), b"resume")
                t0 = time.monotonic()
                verdict = None
                last_print = 0.0
                while verdict is None and not node.stopping:
                    time.sleep(0.05)
                    k = keys_in.take() or (control.pop(0)[0] if control else None)
                    if k in ("n", "k"):
                        verdict = "keep"
                    elif k == "d":
                        verdict = "discard"
                    elif k in ("q", "s"):
                        verdict = "stop"
                    elif time.monotonic() - t0 >= limit_s:
                        verdict = "auto"
                    if time.monotonic() - last_print > 1.0:
                        last_print = time.monotonic()
                        c = rec.recorder.counts
                        drops = sum(rec.dropped.values())
                        lost = sum(current["gaps"].dropped.values())
                        el = time.monotonic() - t0
                        fps = " ".join(f"{k[len('/camera/'):]} {v / max(el, 1e-3):.0f} fps" for k, v in c.items() if k.startswith("/camera/"))
                        console.print(
                            f"episode {idx} {el:5.1f}/{limit_s:.0f} s  state {c.get('/state', 0) / max(el, 1e-3):5.0f} Hz  "
                            f"cmd {c.get('/command', 0) / max(el, 1e-3):4.0f} Hz  {fps}  recorder drops {drops}  frames lost {lost}  "
                            "[n]ext/keep [d]iscard [q]uit",
                            highlight=False,
                            markup=False,
                        )
                _ask(node, control_key(rid, "teleop"), b"pause")
                current["rec"] = None
                if cfg.sim:
                    success = bool(_ask(node, control_key(rid, "status")).get("success"))
                    keep = verdict == "keep" or (verdict == "auto" and (success or cfg.keep_failures)) or (verdict == "stop" and success)
                else:  # no judge on a real robot: the operator discards with 'd'
                    success = verdict != "discard"
                    keep = verdict in ("keep", "auto")
                rec.submit(EpisodeEvent(time.time_ns(), EpisodeEventKind.KEEP if keep else EpisodeEventKind.DISCARD, idx, "success" if success else "failure"))
                summary = rec.close({
                    "success": str(success).lower(), "verdict": str(verdict), "dropped": json.dumps(dict(rec.dropped)),
                    "frames_lost": json.dumps(current["gaps"].dropped),
                })
                if not success:
                    failed += 1
                if keep:
                    from dfmp.collect.episode import read_episode

                    writer.append(episode_arrays(read_episode(path, cameras=export_cfg.image_hw is not None), export_cfg), source=episode_source(path))
                    kept += 1
                    console.print(f"[green]kept[/green] {path.name}: {summary.duration_s:.1f} s, success={success}")
                else:
                    files.discard(path)
                    discarded += 1
                    console.print(f"[yellow]discarded[/yellow] episode {idx} (success={success})")
                if verdict == "stop":
                    break
                time.sleep(cfg.reset_s)
    finally:
        keys_in.close()
        for p in reversed(procs):
            stop_process(p)
    return CollectReport(kept, failed, discarded, files.dir, writer.path, time.perf_counter() - t_start)


# ---------------------------------------------------------------------------- benchmark helper


def measure_teleop_latency(n: int = 1000, rate_hz: float = 200.0, bus: BusConfig | None = None) -> np.ndarray:
    """Leader -> command latency through a teleop node in another process [s], (n,).

    This process publishes leader readings (stamped at send) and a follower state; the spawned
    teleop node turns each into a command; latency = command arrival − leader stamp.
    """
    from dfmp.bus import process as bproc
    from dfmp.bus import spawn_process, stop_process

    rid = "benchteleop"
    bus = bus or BusConfig.from_env()
    ready = bproc.event()
    p = spawn_process(run_teleop_node, rid, 0.8, 1.0, bus, ready, True, name="dfmp-teleop-bench")
    lat: list[float] = []
    got = threading.Event()
    try:
        if not ready.wait(120.0):
            raise CollectError("teleop node did not start")
        with Node("bench", kind="tool", robot_id=rid, config=bus) as node:
            def on_cmd(msg: JointCommand) -> None:
                lat.append((time.time_ns() - msg.stamp_ns) / NS_PER_S)
                got.set()

            node.subscribe(keys.command(rid), JointCommand, on_cmd)
            serve_lease(node, rid, LeaseTable())  # this process stands for the robot: it grants the lease
            state_pub = node.publisher(keys.state(rid))
            lead_pub = node.publisher(keys.leader(rid))
            names = tuple(f"j{i}" for i in range(7))
            q = np.zeros(7)
            for _ in range(20):
                state_pub.put(JointState(time.time_ns(), names, q, q, q, np.zeros(1)))
                time.sleep(0.05)
            period = 1.0 / rate_hz
            warm = 50
            for k in range(n + warm):
                got.clear()
                lead_pub.put(JointCommand(time.time_ns(), q, np.zeros(1), "leader:bench"))
                got.wait(0.5)
                if k == warm:
                    lat.clear()
                time.sleep(period)
    finally:
        stop_process(p)
    return np.asarray(lat)


# ---------------------------------------------------------------------------- replay on a robot node


def replay_on_robot(episode: Any, driver: str, driver_kwargs: dict | None = None, bus: BusConfig | None = None, max_start_gap_rad: float = 0.8) -> Any:
    """Replay ``episode``'s commands on a robot node (its safety layer and interpolator) in real time.

    Refuses to start if the robot is more than ``max_start_gap_rad`` away from the episode's first
    recorded state (naming the joints). Returns a :class:`dfmp.collect.lockstep.ReplayResult` whose
    errors compare the robot's measured joints with the recorded ones at every command time.
    """
    from dfmp.bus import process as bproc
    from dfmp.bus import spawn_process, stop_process
    from dfmp.collect.lockstep import ReplayResult
    from dfmp.collect.mcap_schemas import Stream
    from dfmp.collect.teleop import alignment_gaps
    from dfmp.robots.node import DriverFactory, run_robot_node

    rid = episode.metadata.robot
    cmds = sorted(episode.streams.get(Stream.COMMAND, []), key=lambda m: m.stamp_ns)
    states = sorted(episode.streams.get(Stream.STATE, []), key=lambda m: m.stamp_ns)
    if not cmds or not states:
        raise CollectError(f"{episode.path}: no commands or states to replay")
    kwargs = backend_kwargs(driver, rid, driver_kwargs or {})
    bus = bus or BusConfig.from_env()
    ready = bproc.event()
    p = spawn_process(run_robot_node, rid, DriverFactory(driver, kwargs), "replay", None, bus, 1, 0, name="dfmp-robot", ready=ready)
    latest: dict[str, Any] = {}
    try:
        _wait_ready([p], [ready], 120.0)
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
