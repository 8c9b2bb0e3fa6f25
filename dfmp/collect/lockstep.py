"""Lock-step collection and replay in one process on simulated time (``dfmp collect --fast``, ``dfmp replay``).

Per control tick (``control_hz``, 30 Hz) of :func:`record_episode`::

    obs  = task.observation()                      state + camera renders
    read = scripted leader (the task's expert)     LeaderReading at sim time
    out  = teleop bridge (alignment, ramp, follow) JointCommand
    record state, ee pose, object state, leader, camera frames (JPEG) at the tick's stamp
    robot.command(out.command); robot.step() x k   SafeDriver(SimDriver(world)): safety + ruckig +
                                                   one 2 ms physics step per cycle, to the next tick
    record the command as the first cycle's safety layer passed it (a rejection: an event only)

The robot side is the live robot node's (``SafeDriver`` over the sim backend) on a clock that is
the world's time; the messages go through the same :class:`~dfmp.collect.recorder.EpisodeRecorder`
as a live session, and the files through the same export. Stamps are sim time [ns] (0 at reset).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dfmp.clock import NS_PER_S
from dfmp.collect.errors import CollectError
from dfmp.collect.leaders.scripted import ScriptedLeader
from dfmp.collect.mcap_schemas import Stream
from dfmp.collect.recorder import EpisodeRecorder
from dfmp.collect.teleop import TeleopBridge, TeleopConfig, TeleopPhase
from dfmp.messages import EndEffectorPose, EpisodeEvent, EpisodeEventKind, JointCommand, JointState
from dfmp.robots.cameras import JpegEncoder, SimCamera
from dfmp.robots.node import judged_command
from dfmp.sim.rollout import WorldClock, sim_robot
from dfmp.sim.tasks.base import object_names


@dataclass(frozen=True)
class EpisodeOutcome:
    """One recorded episode: success at the end, control ticks run, measured mode, expert's mode."""

    success: bool
    steps: int
    mode: str | None
    expert_mode: str | None


def _advance(robot: Any, world: Any, until_ns: int) -> None:
    """Cycle the robot (one physics step per cycle) until the world's time reaches ``until_ns``."""
    while world.time_ns < until_ns:
        robot.step()


def record_episode(
    task: Any,
    seed: int,
    recorder: EpisodeRecorder,
    max_steps: int | None = None,
    control_hz: float = 30.0,
    settle_ticks: int = 10,
    jpeg_quality: int = 90,
) -> EpisodeOutcome:
    """Run one scripted episode of ``task`` lock-step and write it to ``recorder`` (not closed)."""
    world = task.world
    obs = task.reset(seed)
    clock = WorldClock(world)
    robot = sim_robot(task)
    robot.connect()
    expert = task.expert(np.random.default_rng([seed, 1]))
    leader = ScriptedLeader(expert, n_joints=task.robot.n_joints, n_grippers=task.robot.n_arms, clock=clock)
    bridge = TeleopBridge(TeleopConfig(source="teleop"), joint_names=task.robot.joint_names)
    enc = JpegEncoder(jpeg_quality)
    cams = {c: SimCamera(c, (lambda c=c: obs[f"images/{c}"]), clock=clock, encoder=enc) for c in task.cameras}
    frames = tuple(a.ee_frame for a in task.robot.arms)
    obj_names = object_names(task)
    n, n_arms = task.robot.n_joints, task.robot.n_arms
    tick_ns = NS_PER_S / control_hz
    max_steps = task.max_steps if max_steps is None else int(max_steps)
    recorder.write(EpisodeEvent(clock.now_ns(), EpisodeEventKind.START, recorder.metadata.episode, f"seed={seed}"))
    held = k = 0
    for k in range(max_steps):
        t = clock.now_ns()
        st = world.joint_state()
        recorder.write(st, Stream.STATE)
        recorder.write(EndEffectorPose(t, frames, world.ee_pose()), Stream.EE_POSE)
        obj = obs["state"][n + n_arms :]
        if obj.size:
            z = np.zeros(obj.size)
            recorder.write(JointState(t, obj_names, obj, z, z), Stream.OBJECTS)
        for cam in cams.values():
            recorder.write(cam.grab(), Stream.CAMERA)
        leader.observe(obs)
        reading = leader.read()
        recorder.write(JointCommand(t, reading.q, reading.gripper, "leader:scripted"), Stream.LEADER)
        out = bridge.step(reading, st.position)
        if out.phase is TeleopPhase.REFUSED:
            raise CollectError(f"seed {seed}: teleop refused to start: {out.message}")
        robot.command(out.command.position, out.command.gripper, out.command.source)
        judged = judged_command(out.command, robot.step().safety)  # the cycle that judges it
        if judged is not None:  # what the safety layer passed is recorded; a rejection only as an event
            recorder.write(judged, Stream.COMMAND if isinstance(judged, JointCommand) else Stream.EVENTS)
        _advance(robot, world, round((k + 1) * tick_ns))
        obs = task.observation()
        held = held + 1 if task.success() else 0
        if held >= settle_ticks:
            break
    success = bool(task.success())
    kind = EpisodeEventKind.KEEP
    recorder.write(EpisodeEvent(clock.now_ns(), kind, recorder.metadata.episode, "success" if success else "failure"))
    return EpisodeOutcome(success, k + 1, task.mode(), getattr(expert, "mode", None))


@dataclass(frozen=True)
class ReplayResult:
    """Replay of an episode's commands: max and mean |q_replayed − q_recorded| over time and joints [rad]."""

    max_joint_error_rad: float
    mean_joint_error_rad: float
    steps: int
    success: bool
    frames: np.ndarray | None


def replay_episode(
    episode: Any, task: Any, seed: int, video_camera: str | None = None, video_hw: tuple[int, int] = (240, 320),
    observer: Callable[[JointState, JointCommand], None] | None = None,
) -> ReplayResult:
    """Play ``episode``'s recorded commands into a fresh ``task`` (reset with ``seed``) through the
    robot node's path (``SafeDriver``: safety layer + ruckig, over the sim backend) and compare the
    joint trajectory with the recording.

    Time origin = the first command's stamp; command k is handed to the robot when sim time reaches
    ``stamp_k − origin``. The error is max |q_sim − q_recorded| over joints, at every command time,
    against the recorded state within 3 ms of it [rad]. Lock-step recordings replay exactly; live
    ones differ by the live loop's timing (a loaded machine runs the 500 Hz loop late).
    ``observer(state, command)``, when given, sees the sim's state and each recorded command as it is
    handed in (``dfmp replay --view`` paces and shows them).
    """
    cmds = sorted(episode.streams.get(Stream.COMMAND, []), key=lambda m: m.stamp_ns)
    states = sorted(episode.streams.get(Stream.STATE, []), key=lambda m: m.stamp_ns)
    if not cmds or not states:
        raise CollectError(f"{episode.path}: no commands or states to replay")
    world = task.world
    task.reset(seed)
    robot = sim_robot(task)
    robot.connect()
    origin = cmds[0].stamp_ns
    rec_t = np.array([s.stamp_ns - origin for s in states])
    rec_q = np.stack([s.position for s in states])
    errs: list[float] = []
    frames = []
    for c in cmds:
        t_rel = c.stamp_ns - origin
        _advance(robot, world, t_rel)
        i = int(np.argmin(np.abs(rec_t - t_rel)))
        if abs(int(rec_t[i]) - t_rel) <= 3_000_000:
            errs.append(float(np.max(np.abs(world.q() - rec_q[i]))))
        if video_camera is not None:
            frames.append(world.render(video_camera, video_hw))
        robot.command(c.position, c.gripper, "replay")
        if observer is not None:
            observer(robot.read_state(), c)
    _advance(robot, world, world.time_ns + 33_333_333)
    safety = robot.safety_counters()
    if safety.get("rejected", 0):
        raise CollectError(f"{episode.path}: the safety layer rejected {safety['rejected']} replayed commands")
    e = np.asarray(errs) if errs else np.zeros(1)
    return ReplayResult(float(e.max()), float(e.mean()), len(cmds), bool(task.success()), np.stack(frames) if frames else None)
