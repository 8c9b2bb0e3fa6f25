"""Lock-step collection and replay in one process on simulated time (``dfmp collect --fast``, ``dfmp replay``).

Per control tick (``control_hz``, 30 Hz) of :func:`record_episode`::

    obs  = task.observation()                      state + camera renders
    read = scripted leader (the task's expert)     LeaderReading at sim time
    out  = teleop bridge (alignment, ramp, follow) JointCommand
    record state, ee pose, object state, leader, command, camera frames (JPEG) at the tick's stamp
    world.step_control(command, substeps)          physics to the next tick (500 Hz steps)

The messages go through the same :class:`~collect.recorder.EpisodeRecorder` as a live session, and
the files through the same export. Stamps are the sim world's time [ns] (0 at reset).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from collect.cameras import JpegEncoder, SimCamera
from collect.errors import CollectError
from collect.leaders.scripted import ScriptedLeader
from collect.mcap_schemas import Stream
from collect.recorder import EpisodeRecorder
from collect.teleop import TeleopBridge, TeleopConfig, TeleopPhase
from dfmp.messages import EndEffectorPose, EpisodeEvent, EpisodeEventKind, JointCommand, JointState


class _WorldClock:
    """The sim world's time as a :class:`dfmp.clock.Clock` (sleeping is not possible)."""

    def __init__(self, world: Any) -> None:
        self.world = world

    def now_ns(self) -> int:
        return int(self.world.time_ns)

    def sleep_until_ns(self, t_ns: int) -> None:
        raise CollectError("lock-step time moves with the physics, not by sleeping")


@dataclass(frozen=True)
class EpisodeOutcome:
    """One recorded episode: success at the end, control ticks run, measured mode, expert's mode."""

    success: bool
    steps: int
    mode: str | None
    expert_mode: str | None


def object_names(task: Any) -> tuple[str, ...]:
    """Names of the task's object-state entries, from its ``state_layout`` (e.g. block_xyz -> 3 names)."""
    n_obj = task.obs_dim - task.robot.n_joints - 1
    names: list[str] = []
    for part in getattr(task, "state_layout", ())[2:]:
        if part.endswith("wxyz"):
            names += [f"{part[:-4]}{c}" for c in "wxyz"]
        elif part.endswith("xyz"):
            names += [f"{part[:-3]}{c}" for c in "xyz"]
        else:
            names.append(part)
    return tuple(names) if len(names) == n_obj else tuple(f"object{i}" for i in range(n_obj))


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
    clock = _WorldClock(world)
    expert = task.expert(np.random.default_rng([seed, 1]))
    leader = ScriptedLeader(expert, n_joints=task.robot.n_joints, n_grippers=task.robot.n_arms, clock=clock)
    bridge = TeleopBridge(TeleopConfig(source="teleop"), joint_names=task.robot.joint_names)
    enc = JpegEncoder(jpeg_quality)
    cams = {c: SimCamera(c, (lambda c=c: obs[f"images/{c}"]), clock=clock, encoder=enc) for c in task.cameras}
    frames = tuple(a.ee_frame for a in task.robot.arms)
    obj_names = object_names(task)
    n, n_arms = task.robot.n_joints, task.robot.n_arms
    ratio = world.physics_hz / control_hz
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
        recorder.write(out.command, Stream.COMMAND)
        steps = round((k + 1) * ratio) - round(k * ratio)
        world.step_control(out.command.position, out.command.gripper, steps)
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
    """Replay of an episode's commands: max |q_replayed − q_recorded| over time and joints [rad], ticks, frames."""

    max_joint_error_rad: float
    steps: int
    success: bool
    frames: np.ndarray | None


def replay_episode(
    episode: Any, task: Any, seed: int, video_camera: str | None = None, video_hw: tuple[int, int] = (240, 320)
) -> ReplayResult:
    """Play ``episode``'s recorded commands into a fresh ``task`` (reset with ``seed``) through the
    robot's :class:`robots.safety.SafetyLayer`, and compare the joint trajectory with the recording.
    """
    from robots.safety import Command, SafetyLayer

    cmds = sorted(episode.streams.get(Stream.COMMAND, []), key=lambda m: m.stamp_ns)
    states = sorted(episode.streams.get(Stream.STATE, []), key=lambda m: m.stamp_ns)
    if not cmds or not states:
        raise CollectError(f"{episode.path}: no commands or states to replay")
    world = task.world
    task.reset(seed)
    safety = SafetyLayer(task.robot, dt_s=world.dt_s)
    safety.reset(world.q(), world.gripper())
    rec_t = np.array([s.stamp_ns for s in states])
    rec_q = np.stack([s.position for s in states])
    err = 0.0
    frames = []
    for k, c in enumerate(cmds):
        # state recorded at this command's tick, compared before the command acts
        i = int(np.searchsorted(rec_t, world.time_ns, side="right") - 1)
        if i >= 0 and abs(int(rec_t[i]) - world.time_ns) <= 1_000_000:
            err = max(err, float(np.max(np.abs(world.q() - rec_q[i]))))
        if video_camera is not None:
            frames.append(world.render(video_camera, video_hw))
        out = safety.filter(world.time_ns, Command(c.position, c.gripper, world.time_ns, c.source))
        t_next = cmds[k + 1].stamp_ns if k + 1 < len(cmds) else c.stamp_ns + (cmds[1].stamp_ns - cmds[0].stamp_ns if len(cmds) > 1 else 33_333_333)
        steps = max(1, round((t_next - world.time_ns) / (world.dt_s * 1e9)))
        world.step_control(out.q_target, out.gripper, steps)
    return ReplayResult(err, len(cmds), bool(task.success()), np.stack(frames) if frames else None)
