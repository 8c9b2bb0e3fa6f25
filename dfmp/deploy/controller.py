"""The 30 Hz controller: one ``step(now_ns, state)`` per control cycle, ruckig's shape.

    ctrl = Controller(get_robot_spec("ur5"), ControllerConfig(action_space=ActionSpace.JOINT))
    ctrl.on_chunk(chunk, arrival_ns)          # whenever the policy publishes one (thread-safe)
    out = ctrl.step(now_ns, joint_state)      # every cycle -> ControllerOutput
    if out.command is not None:
        robot.command(out.command)           # joint targets for the robot's ruckig interpolator

Per cycle: the :class:`~dfmp.deploy.scheduler.ChunkScheduler` gives the action for ``now`` (by the
chunk's timestamps); an end-effector action (xyz [m] + wxyz + gripper per arm) becomes joint
targets through the mink IK of :class:`dfmp.robots.ik.IKSolver`, seeded with the last joint target; a
joint action is split into joints [rad] and grippers [0, 1]. The robot's own interpolator (ruckig,
at the driver's rate) and safety layer take it from there.

Holding: no fresh chunk for ``chunk_timeout_s``, a plan that ran out, or an action that cannot be
used (NaN/Inf, IK error) → the output says why and commands the last target again, so the robot
settles where it was heading and stays there. Before the first usable action nothing is sent (the
robot node holds where it is). A non-finite number never reaches a :class:`JointCommand`.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np

from dfmp.clock import NS_PER_S
from dfmp.deploy.errors import DeployError
from dfmp.deploy.scheduler import ChunkScheduler, SchedulerConfig, ScheduleStatus
from dfmp.errors import DfmpError
from dfmp.messages import EE_DIM_PER_ARM, ActionChunk, ActionSpace, JointCommand, JointState
from dfmp.rate import CycleReport

if TYPE_CHECKING:
    from dfmp.robots.ik import IKSolver
    from dfmp.robots.spec import RobotSpec

SOURCE = "controller"
FEEDFORWARD_GAP_S = 0.0
"""The robot node's ``SafetyConfig.feedforward_gap_s`` under a policy (``dfmp deploy``, ``dfmp eval --robot-path``):
off. The safety layer's feed-forward passes the stream's velocity (difference of the last two targets) to the
jerk-limited interpolator; a teleop stream is smooth and gains from it, but a policy's stream steps at chunk
boundaries, and each step became a velocity target the UR5's interpolator (jerk limit 80 rad/s^3) overshot.
Measured on one camera ``pick_place`` checkpoint (8 chunks / 4, 6 Euler steps), the same seeds: live 10 of 20 with
the feed-forward, 16 of 20 without; lock-step through the robot path 16 % of 50 with it, 16 of 20 without (lock-step
with the targets straight to the actuators: 90 % of 50)."""


class ControlStatus(Enum):
    """What one control step did."""

    OK = "ok"  # commanded the plan's action for now
    WAITING = "waiting"  # no usable action yet: nothing sent
    HOLD_TIMEOUT = "hold_timeout"  # no fresh chunk within the timeout: hold the last target
    HOLD_STALE = "hold_stale"  # every chunk ended before now: hold the last target
    REJECTED = "rejected"  # the action was non-finite or IK failed: hold the last target (counted)

    @property
    def holding(self) -> bool:
        return self in (ControlStatus.HOLD_TIMEOUT, ControlStatus.HOLD_STALE, ControlStatus.REJECTED)


@dataclass(frozen=True)
class ControllerConfig:
    """Controller settings.

    Attributes:
        hz: control rate [Hz] (the chunk's ``dt_ns`` should match it).
        action_space: JOINT (n + 1 per arm) or EE (8 per arm) actions.
        chunk_timeout_s: hold when no chunk arrived for this long [s].
        scheduler: chunk switching settings.
    """

    hz: float = 30.0
    action_space: ActionSpace = ActionSpace.JOINT
    chunk_timeout_s: float = 0.5
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.hz) and 0 < self.hz <= 1000):
            raise DeployError(f"controller hz must be in (0, 1000], got {self.hz!r}")
        if not (np.isfinite(self.chunk_timeout_s) and self.chunk_timeout_s > 0):
            raise DeployError(f"chunk_timeout_s must be > 0 [s], got {self.chunk_timeout_s!r}")
        try:
            object.__setattr__(self, "action_space", ActionSpace(self.action_space))
        except ValueError:
            raise DeployError(f"unknown action space {self.action_space!r}; allowed: {[a.name for a in ActionSpace]}") from None

    @property
    def period_ns(self) -> int:
        return int(round(NS_PER_S / self.hz))


@dataclass(frozen=True, eq=False)
class ControllerOutput:
    """What one :meth:`Controller.step` did.

    Attributes:
        stamp_ns: the step's time [ns].
        command: joint targets to send (None while WAITING).
        status: see :class:`ControlStatus`; ``reason`` says more when not OK.
        reason: human-readable cause ("" when OK).
        new_chunk: the action came from a chunk not used before.
        chunk_seq: seq of that chunk (-1 if none).
        latency_ns: ``now - chunk.stamp_ns`` when ``new_chunk`` (observation → first command) else 0 [ns].
        age_ns: ``now - chunk.stamp_ns`` of the chunk in use [ns].
        action: (D,) the action taken from the plan (None if there was none).
        overrun: the cycle that led to this step started late (from the rate loop's report).
        duration_us: compute time of this step [µs] (IK included).
    """

    stamp_ns: int
    command: JointCommand | None
    status: ControlStatus
    reason: str = ""
    new_chunk: bool = False
    chunk_seq: int = -1
    latency_ns: int = 0
    age_ns: int = 0
    action: np.ndarray | None = None
    overrun: bool = False
    duration_us: float = 0.0


def action_dim(spec: RobotSpec, space: ActionSpace) -> int:
    """D_a of ``space`` on ``spec``: ``n + 1`` per arm for JOINT, 8 per arm for EE."""
    return spec.action_dim_joint if space is ActionSpace.JOINT else EE_DIM_PER_ARM * spec.n_arms


class Controller:
    """Chunk scheduler + action mapping + holding (see the module docstring).

    Args:
        spec: the robot.
        config: settings; defaults (30 Hz, joint actions, prefix switching) when None.
        ik: IK for EE actions; built from ``spec`` on first need when None.
    """

    def __init__(self, spec: RobotSpec, config: ControllerConfig | None = None, ik: IKSolver | None = None) -> None:
        self.spec = spec
        self.config = config if config is not None else ControllerConfig()
        self.action_dim = action_dim(spec, self.config.action_space)
        self.scheduler = ChunkScheduler(self.config.scheduler, self.action_dim)
        self._ik = ik
        self._lock = threading.Lock()
        self._last_chunk_ns: int | None = None
        self._q_target: np.ndarray | None = None
        self._g_target: np.ndarray | None = None
        self.counters: Counter[str] = Counter()

    def prepare(self) -> None:
        """Do before the first cycle what would otherwise make it late: build the IK for EE actions (mink loads
        the robot model) and solve once at home. Without it the first commanded cycle of an EE checkpoint overran
        its period in every live bimanual run measured."""
        if self.config.action_space is ActionSpace.EE:
            from dfmp.robots.kinematics import Kinematics

            home = np.asarray(self.spec.q_home, dtype=np.float64)
            self._ik_solver().solve_full(home, Kinematics(self.spec).fk(home))

    # ------------------------------------------------------------------ input

    def on_chunk(self, chunk: ActionChunk, arrival_ns: int) -> bool:
        """Hand a chunk to the scheduler (thread-safe); False when refused (counted in ``counters``)."""
        if chunk.action_space is not self.config.action_space:
            self.counters["chunk_wrong_space"] += 1
            return False
        with self._lock:
            ok = self.scheduler.add(chunk)
            if ok:
                self._last_chunk_ns = int(arrival_ns)
        self.counters["chunks" if ok else "chunks_refused"] += 1
        return ok

    def reset(self) -> None:
        """Forget chunks and targets (a new episode); counters are kept."""
        with self._lock:
            self.scheduler.clear()
            self._last_chunk_ns = None
            self._q_target = self._g_target = None

    @property
    def last_target(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(q (n,) [rad], gripper (g,)) last commanded, or None."""
        return None if self._q_target is None else (self._q_target.copy(), self._g_target.copy())

    # ------------------------------------------------------------------ the cycle

    def _ik_solver(self) -> IKSolver:
        if self._ik is None:
            from dfmp.robots.ik import IKSolver

            self._ik = IKSolver(self.spec)
        return self._ik

    def _to_joints(self, action: np.ndarray, state: JointState) -> tuple[np.ndarray, np.ndarray]:
        """(q (n,) [rad], gripper (g,) in [0, 1]) for an action (D,)."""
        if self.config.action_space is ActionSpace.JOINT:
            q, g = self.spec.split_action(action)
            return q, np.clip(g, 0.0, 1.0)
        per_arm = action.reshape(self.spec.n_arms, EE_DIM_PER_ARM)
        pose = per_arm[:, :7].copy()
        pose[:, 3:] /= np.linalg.norm(pose[:, 3:], axis=1, keepdims=True)
        seed = self._q_target if self._q_target is not None else np.asarray(state.position, float)
        res = self._ik_solver().solve_full(seed, pose)
        if not res.converged:
            self.counters["ik_not_converged"] += 1
        return res.q, np.clip(per_arm[:, 7], 0.0, 1.0)

    def _hold(self, now_ns: int, status: ControlStatus, reason: str, **kw) -> ControllerOutput:
        self.counters[status.value] += 1
        cmd = None
        if self._q_target is not None:
            cmd = JointCommand(now_ns, self._q_target.copy(), self._g_target.copy(), SOURCE)
        elif status is not ControlStatus.WAITING:
            status, reason = ControlStatus.WAITING, f"{reason}; nothing commanded yet"
        return ControllerOutput(now_ns, cmd, status, reason, **kw)

    def step(self, now_ns: int, state: JointState, cycle: CycleReport | None = None) -> ControllerOutput:
        """One control cycle at ``now_ns`` [ns] with the newest measured ``state``."""
        t0 = time.perf_counter_ns()
        overrun = bool(cycle is not None and cycle.overrun)
        if overrun:
            self.counters["overruns"] += 1
        with self._lock:
            sched = self.scheduler.action_at(now_ns)
            last_chunk_ns = self._last_chunk_ns
        kw = {"overrun": overrun}
        if sched.status is ScheduleStatus.NO_CHUNK:
            out = self._hold(now_ns, ControlStatus.WAITING, "no chunk received yet", **kw)
        elif last_chunk_ns is not None and now_ns - last_chunk_ns > self.config.chunk_timeout_s * NS_PER_S:
            gap_ms = (now_ns - last_chunk_ns) / 1e6
            out = self._hold(
                now_ns, ControlStatus.HOLD_TIMEOUT,
                f"no fresh chunk for {gap_ms:.0f} ms (timeout {self.config.chunk_timeout_s * 1e3:.0f} ms)", **kw,
            )
        elif sched.status is ScheduleStatus.STALE:
            out = self._hold(now_ns, ControlStatus.HOLD_STALE, "the plan ended before now (chunks too late)", **kw)
        else:
            out = self._command(now_ns, sched, state, kw)
        dur = (time.perf_counter_ns() - t0) / 1e3
        return ControllerOutput(**{**out.__dict__, "duration_us": dur})

    def _command(self, now_ns: int, sched, state: JointState, kw: dict) -> ControllerOutput:
        info = {
            "new_chunk": sched.new_chunk,
            "chunk_seq": sched.chunk_seq,
            "age_ns": sched.age_ns,
            "latency_ns": sched.age_ns if sched.new_chunk else 0,
            "action": sched.action,
            **kw,
        }
        if not np.all(np.isfinite(sched.action)):
            return self._hold(now_ns, ControlStatus.REJECTED, f"non-finite action {sched.action.tolist()}", **info)
        try:
            q, g = self._to_joints(sched.action, state)
        except DfmpError as e:  # IKError, a bad split: never let a bad action crash the loop
            return self._hold(now_ns, ControlStatus.REJECTED, f"{type(e).__name__}: {e}", **info)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(g))):
            return self._hold(now_ns, ControlStatus.REJECTED, "IK returned a non-finite configuration", **info)
        self._q_target, self._g_target = q, g
        self.counters["ok"] += 1
        return ControllerOutput(now_ns, JointCommand(now_ns, q.copy(), g.copy(), SOURCE), ControlStatus.OK, **info)

    def __repr__(self) -> str:
        return f"Controller({self.spec.name}, {self.config.hz:g} Hz, {self.config.action_space.name}, {dict(self.counters)})"
