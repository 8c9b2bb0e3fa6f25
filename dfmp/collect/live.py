"""Live collection over Zenoh: separate processes on the wall clock (``dfmp collect`` without ``--fast``).

    sim node      (robot)    :mod:`dfmp.sim.node` — the task world at 500 Hz, its objects, cameras, reset
      or robot node (robot)  a real driver (:func:`dfmp.robots.node.run_robot_node`: ur5, franka, kinematic)
    camera nodes  (camera)   OpenCV devices or files (real robots; sim cameras render in the sim node)
    leader node   (leader)   any registered leader (:mod:`dfmp.collect.nodes`), with the teleop bridge in the
                             same process (TeleopService: each reading + state -> ``command`` under the
                             lease, one bus hop from the reading to the robot); it still publishes every
                             reading on ``leader`` for the recording
    this process  (recorder) subscribes to everything into a QueuedRecorder; the episodes go through the
                             one episode loop (:mod:`dfmp.collect.loop`); episode control from the
                             terminal (n keep, d discard, q stop) or the ``episode/<verb>`` queryables.
                             It is the one reader of the terminal: for a keyboard leader it hands every
                             other key to the leader node (``collect/keys``)

Every stamp is wall time (``time.time_ns``), so streams from different processes line up.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dfmp.bus import BusConfig, Node, keys
from dfmp.collect.config import CollectConfig, CollectReport
from dfmp.collect.errors import CollectError
from dfmp.collect.keyboard import KeyReader, stdin_tty_fd
from dfmp.collect.loop import Session, Take, run_episodes
from dfmp.collect.nodes import (
    CameraNodeConfig,
    LeaderNodeConfig,
    TeleopNodeConfig,
    control_key,
    driver_options,
    run_camera_node,
    run_leader_node,
)
from dfmp.messages import (
    CameraFrame,
    EndEffectorPose,
    EpisodeEvent,
    EpisodeEventKind,
    JointCommand,
    JointState,
)

__all__ = ["ask", "control_key", "leader_options", "run_live_collect"]


def ask(node: Node, key: str, payload: bytes = b"", timeout_s: float = 15.0) -> dict:
    """A control queryable's JSON reply (:meth:`Node.ask`); every failure is a :class:`CollectError`."""
    return node.ask(key, payload, timeout_s, error=CollectError)


@dataclass(frozen=True)
class Plan:
    """One process to start: its entry point, its config, its process name."""

    name: str
    target: Any
    config: Any


def leader_options(cfg: CollectConfig) -> dict[str, Any]:
    """The constructor options of ``cfg``'s leader."""
    from dfmp.collect.leaders import LEADERS

    return LEADERS.get(cfg.leader).options(cfg.robot, cfg.task, cfg.port)


def process_plan(cfg: CollectConfig, camera_hz: float) -> list[Plan]:
    """The processes of a live collection of ``cfg``, robot first."""
    from dfmp.robots.spec import get_robot_spec

    rid = cfg.robot
    if cfg.sim:
        from dfmp.sim.node import SimNodeConfig, run_sim_node

        robot = Plan("robot", run_sim_node, SimNodeConfig(
            robot_id=rid, robot=rid, task=cfg.task, seed=cfg.seed, cameras=tuple(cfg.cameras), image_hw=tuple(cfg.image_hw),
            camera_hz=camera_hz, objects_hz=cfg.control_hz, ee_pose_hz=cfg.control_hz))
    else:
        from dfmp.collect.nodes import RobotNodeConfig, run_robot
        from dfmp.robots.node import DriverFactory

        spec = get_robot_spec(rid)
        driver = cfg.driver or rid
        robot = Plan("robot", run_robot, RobotNodeConfig(
            rid, DriverFactory(driver, driver_options(driver, rid, cfg.driver_kwargs)),
            ee_pose_every=max(1, round(spec.driver_hz / cfg.control_hz))))
    options = leader_options(cfg)
    plans = [robot, Plan("leader", run_leader_node,
                         LeaderNodeConfig(rid, cfg.leader, options, cfg.leader_hz, teleop=TeleopNodeConfig(rid)))]
    plans += [Plan(f"camera-{name}", run_camera_node, CameraNodeConfig(rid, name, src, camera_hz)) for name, src in cfg.camera_sources]
    return plans


class LiveRecorder:
    """This process's part: subscribes to every stream into the current episode's recorder and records
    one episode per :meth:`record` (pause teleop, reset, plan, resume, wait for a verdict, pause)."""

    def __init__(self, cfg: CollectConfig, node: Node, keys_in: KeyReader, camera_hz: float, settle_s: float,
                 calibration: str) -> None:
        from dfmp.collect.mcap_schemas import Stream
        from dfmp.log import make_console
        from dfmp.robots.spec import get_robot_spec

        self.cfg, self.node, self.keys_in = cfg, node, keys_in
        self.spec = get_robot_spec(cfg.robot)
        self.camera_hz, self.settle_s, self.calibration = camera_hz, settle_s, calibration
        self.console = make_console()
        self.rec: Any = None
        self.gaps: Any = None
        self.control: list[str] = []
        rid = cfg.robot
        # commands as the safety layer passed them (applied), rejections only as counted events, never as data
        for key, typ, stream in ((keys.state(rid), JointState, Stream.STATE),
                                 (keys.command_applied(rid), JointCommand, Stream.COMMAND),
                                 (keys.command_rejected(rid), EpisodeEvent, Stream.EVENTS),
                                 (keys.leader(rid), JointCommand, Stream.LEADER), (keys.ee_pose(rid), EndEffectorPose, Stream.EE_POSE),
                                 (keys.objects(rid), JointState, Stream.OBJECTS), (keys.cameras(rid), CameraFrame, Stream.CAMERA)):
            node.subscribe(key, typ, self._sink(stream))
        for verb in ("keep", "discard", "stop"):
            node.queryable(keys.episode(rid, verb), lambda _p, v=verb: (self.control.append(v), b"{}")[1])

    def _sink(self, stream: Any) -> Any:
        from dfmp.collect.mcap_schemas import Stream

        def cb(msg: Any) -> None:
            rec = self.rec
            if rec is not None:
                if stream is Stream.CAMERA:
                    self.gaps.update(msg)  # frames lost between camera and recorder
                rec.submit(msg, stream, time.time_ns())

        return cb

    def _verdict(self, t0: float, limit_s: float, idx: int) -> str | None:
        verdict = self.keys_in.take() or (self.control.pop(0) if self.control else None)
        if verdict is not None:
            return verdict
        if time.monotonic() - t0 >= limit_s:
            return "auto"
        return None

    def _print(self, idx: int, t0: float, limit_s: float) -> None:
        c = self.rec.recorder.counts
        el = max(time.monotonic() - t0, 1e-3)
        fps = " ".join(f"{k[len('/camera/'):]} {v / el:.0f} fps" for k, v in c.items() if k.startswith("/camera/"))
        self.console.print(
            f"episode {idx} {el:5.1f}/{limit_s:.0f} s  state {c.get('/state', 0) / el:5.0f} Hz  cmd {c.get('/command', 0) / el:4.0f} Hz  "
            f"{fps}  recorder drops {sum(self.rec.dropped.values())}  frames lost {sum(self.gaps.dropped.values())}  "
            "[n]ext/keep [d]iscard [q]uit", highlight=False, markup=False)

    def record(self, idx: int, seed: int, path: Path) -> Take:
        from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder, QueuedRecorder
        from dfmp.robots.cameras import FrameGapCounter
        from dfmp.sim.node import sim_key

        cfg, node, rid = self.cfg, self.node, self.cfg.robot
        ask(node, control_key(rid, "teleop"), b"pause")
        if cfg.sim:
            ask(node, sim_key(rid, "reset"), json.dumps({"seed": seed}).encode())
        plan = ask(node, control_key(rid, "leader"), json.dumps({"seed": seed}).encode())
        limit_s = cfg.max_seconds or (float(plan["duration_s"]) + self.settle_s if plan.get("duration_s") else 60.0)
        cams = cfg.cameras if cfg.sim else tuple(n for n, _ in cfg.camera_sources)
        meta = EpisodeMetadata(
            robot=rid, task=cfg.task, episode=idx, control_hz=cfg.control_hz, leader=cfg.leader,
            joint_names=self.spec.joint_names, n_arms=self.spec.n_arms, calibration=self.calibration,
            rates_hz={"state": float(self.spec.driver_hz), "leader": cfg.leader_hz, **{f"camera/{c}": self.camera_hz for c in cams}},
            extra={"seed": str(seed), "mode": "live", "backend": "sim" if cfg.sim else (cfg.driver or rid)},
        )
        rec = QueuedRecorder(EpisodeRecorder(path, meta))
        rec.submit(EpisodeEvent(time.time_ns(), EpisodeEventKind.START, idx, f"seed={seed}"))
        self.gaps = FrameGapCounter()
        self.rec = rec
        ask(node, control_key(rid, "teleop"), b"resume")
        self.console.print(f"episode {idx} (seed {seed}): recording, up to {limit_s:.0f} s; [n]ext/keep [d]iscard [q]uit",
                           highlight=False, markup=False)
        t0 = last_print = time.monotonic()
        verdict = None
        while verdict is None and not node.stopping:
            time.sleep(0.05)
            verdict = self._verdict(t0, limit_s, idx)
            if time.monotonic() - last_print > 1.0:
                last_print = time.monotonic()
                self._print(idx, t0, limit_s)
        ask(node, control_key(rid, "teleop"), b"pause")
        self.rec = None
        if cfg.sim:
            success = bool(ask(node, sim_key(rid, "status")).get("success"))
            keep = verdict == "keep" or (verdict == "auto" and (success or cfg.keep_failures)) or (verdict == "stop" and success)
        else:  # no judge on a real robot: the operator discards with 'd'
            success = verdict != "discard"
            keep = verdict in ("keep", "auto")
        rec.submit(EpisodeEvent(time.time_ns(), EpisodeEventKind.KEEP if keep else EpisodeEventKind.DISCARD, idx,
                                "success" if success else "failure"))
        summary = rec.close({"success": str(success).lower(), "verdict": str(verdict), "dropped": json.dumps(dict(rec.dropped)),
                             "frames_lost": json.dumps(self.gaps.dropped)})
        return Take(success, keep, stop=verdict == "stop" or node.stopping, note=f"{summary.duration_s:.1f} s")

    def done(self, idx: int, seed: int, take: Take, kept: bool) -> None:
        if kept:
            self.console.print(f"[green]kept[/green] episode {idx}: {take.note}, success={take.success}")
        else:
            self.console.print(f"[yellow]discarded[/yellow] episode {idx} (success={take.success})")
        if not take.stop:
            time.sleep(self.cfg.reset_s)


def run_live_collect(cfg: CollectConfig, bus: BusConfig | None = None, camera_hz: float = 30.0, settle_s: float = 1.0) -> CollectReport:
    """Live ``dfmp collect`` (see the module docstring)."""
    from dfmp.bus import process as bproc
    from dfmp.bus import spawn_process, stop_process
    from dfmp.collect.leaders import LEADERS
    from dfmp.robots.spec import get_robot_spec

    bus = bus or BusConfig.from_env()
    spec = get_robot_spec(cfg.robot)
    leader, options = LEADERS.get(cfg.leader), leader_options(cfg)
    if leader.terminal_keys and stdin_tty_fd() is None:
        raise CollectError(f"--leader {cfg.leader} reads the keys typed in this terminal, but standard input is not a terminal: "
                           "run dfmp collect in one (over SSH: ssh -t HOST dfmp collect ...)")
    leader.preflight(options)
    session = Session.open(cfg, spec.joint_names, spec.n_arms,
                           cameras=tuple(cfg.cameras) if cfg.sim else tuple(n for n, _ in cfg.camera_sources))
    calibration = leader.calibration_json(cfg.robot)
    plans = process_plan(cfg, camera_hz)
    events = {p.name: bproc.event() for p in plans}
    procs: dict[str, Any] = {}
    try:
        for p in plans:
            procs[p.name] = spawn_process(p.target, p.config, bus=bus, ready=events[p.name], name=f"dfmp-{p.name}")
        bproc.wait_ready(procs, events, 120.0, CollectError)
        with Node("recorder", kind="recorder", robot_id=cfg.robot, config=bus) as node:
            def to_leader(text: str) -> None:
                ask(node, control_key(cfg.robot, "keys"), text.encode(), timeout_s=1.0)

            with KeyReader(on_keys=to_leader if leader.terminal_keys else None) as keys_in:
                live = LiveRecorder(cfg, node, keys_in, camera_hz, settle_s, calibration)
                usage = leader.usage(options)
                if usage:
                    live.console.print(usage, highlight=False, markup=False)
                return run_episodes(session, live.record, live.done, stopping=lambda: node.stopping)
    finally:
        for p in reversed(list(procs.values())):
            stop_process(p)
        session.close()
