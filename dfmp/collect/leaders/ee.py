"""End-effector leaders: an input device moves a TCP target, mink IK turns it into joint targets.

The follower copies joint positions (like a Gello's), so a device without joints — a keyboard, a
SpaceMouse — drives a target pose instead: each :meth:`read` takes the device's motions since the last
read from its :class:`MotionSource` (translations [m] and rotations [rad] in the robot's base frame,
rotations about the TCP's own origin), moves the target, and solves ``IKSolver(spec).solve`` warm-started
from the previous joint target, so the reading is always inside the joint limits. A target the arm cannot
reach is pulled back to the pose IK reached (it never runs away beyond the workspace). Safety, episode keys
and recording are the teleop bridge's and the robot node's, exactly as for Gello.

:meth:`EndEffectorLeader.align` starts from the follower's joints and gripper (``starts_from_follower``: the
leader node aligns it at every episode start, so the bridge's start-up check passes at once). One arm only.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from dfmp.clock import NS_PER_S, Clock, WallClock
from dfmp.collect.errors import LeaderError
from dfmp.collect.leaders.base import Leader, LeaderReading


@dataclass(frozen=True)
class Motion:
    """One input event: ``translate`` (3,) [m] and ``rotate`` (3,) [rad, axis·angle] in the robot base
    frame, and ``gripper``: None (unchanged), a target in [0, 1], or ``"toggle"``."""

    translate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gripper: float | str | None = None


class MotionSource(ABC):
    """Where the motions come from (a terminal, a SpaceMouse, a gamepad). No robot knowledge."""

    def connect(self) -> None:
        return None

    @abstractmethod
    def poll(self, now_ns: int) -> list[Motion]:
        """The motions since the last poll (never blocks)."""

    def close(self) -> None:
        return None


SPEED_MPS, SPEED_RPS = 0.10, 0.6
"""Default TCP speed of a deflection device at full deflection [m/s], [rad/s]."""
AxisMap = tuple[tuple[int, float], ...]
"""For the base axes x, y, z, roll, pitch, yaw in turn: (device axis index, sign)."""


class DeflectionSource(MotionSource):
    """A device whose deflection sets the TCP's speed (a SpaceMouse, a gamepad's sticks).

    A subclass reads the device in :meth:`latest`: its raw axes (m,) in [-1, 1] and buttons (0/1) now. Each
    :meth:`poll` turns them into one motion over the time since the last poll: base axis k moves by
    ``sign_k · raw[a_k] · speed_k · dt`` with ``(a_k, sign_k) = axis_map[k]`` (speed [m/s] for x, y, z,
    [rad/s] for roll, pitch, yaw; |raw| below ``deadband`` counts as 0); a press (0 -> 1) of button
    ``close_button`` closes the gripper, of ``open_button`` opens it.
    """

    def __init__(self, axis_map: AxisMap, speed_mps: float, speed_rps: float, deadband: float,
                 close_button: int = 0, open_button: int = 1) -> None:
        if not (speed_mps > 0 and speed_rps > 0 and 0 <= deadband < 1):
            raise LeaderError(f"{type(self).__name__} needs speeds > 0 and a deadband in [0, 1); got {speed_mps}, {speed_rps}, {deadband}")
        if len(axis_map) != 6 or any(a < 0 for a, _ in axis_map):
            raise LeaderError(f"axis_map needs 6 (device axis >= 0, sign) pairs, got {axis_map}")
        self.axis_map = tuple((int(a), float(sign)) for a, sign in axis_map)
        self.speed = np.array([speed_mps] * 3 + [speed_rps] * 3)
        self.deadband = deadband
        self.close_button, self.open_button = close_button, open_button
        self._last_ns: int | None = None
        self._buttons: tuple[int, ...] = ()

    @abstractmethod
    def latest(self) -> tuple[np.ndarray, tuple[int, ...]]:
        """The device now: raw axes (m,) in [-1, 1] and buttons (0 or 1 each)."""

    def poll(self, now_ns: int) -> list[Motion]:
        raw, buttons = self.latest()
        raw = np.asarray(raw, dtype=np.float64)
        dt = 0.0 if self._last_ns is None else max(0.0, (now_ns - self._last_ns) / NS_PER_S)
        self._last_ns = now_ns
        if not np.all(np.isfinite(raw)):
            raise LeaderError(f"{type(self).__name__} gave non-finite axes {raw.tolist()}")
        raw = np.where(np.abs(raw) < self.deadband, 0.0, np.clip(raw, -1.0, 1.0))
        axes = np.array([sign * raw[a] if a < raw.size else 0.0 for a, sign in self.axis_map])
        step = axes * self.speed * dt
        out = [Motion(translate=tuple(step[:3]), rotate=tuple(step[3:]))]
        pressed = {i for i, b in enumerate(buttons) if b and (i >= len(self._buttons) or not self._buttons[i])}
        self._buttons = buttons
        if self.close_button in pressed:
            out.append(Motion(gripper=1.0))
        if self.open_button in pressed:
            out.append(Motion(gripper=0.0))
        return out


def _rotvec_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis·angle vector (3,) [rad] (Rodrigues)."""
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.eye(3)
    k = r / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


class EndEffectorLeader(Leader):
    """A :class:`MotionSource` driving the TCP of ``robot`` through mink IK.

    Args:
        robot: robot spec name (one arm).
        source: the input device.
        q_start: (n,) joints to start from [rad] (default the spec's home; see :meth:`align`).
        max_step_m, max_step_rad: the most one read moves the target (a burst of events is capped) [m], [rad].
        clock: time base of the readings' stamps.
    """

    starts_from_follower: ClassVar[bool] = True

    @classmethod
    def options(cls, robot: str, task: str, port: str) -> dict[str, Any]:
        return {"robot": robot}

    def __init__(self, robot: str, source: MotionSource, q_start: np.ndarray | None = None,
                 max_step_m: float = 0.05, max_step_rad: float = 0.3, clock: Clock | None = None) -> None:
        from dfmp.robots.ik import IKSolver
        from dfmp.robots.kinematics import Kinematics
        from dfmp.robots.spec import get_robot_spec

        self.spec = get_robot_spec(robot)
        if self.spec.n_arms != 1:
            raise LeaderError(f"end-effector leaders drive one arm; {robot} has {self.spec.n_arms}")
        self.source = source
        self.clock = clock or WallClock()
        self.ik = IKSolver(self.spec)
        self.kin = Kinematics(self.spec)
        self.n_joints, self.n_grippers = self.spec.n_joints, 1
        self.max_step_m, self.max_step_rad = max_step_m, max_step_rad
        self.gripper = 0.0
        self.unreachable = 0  # reads whose target IK could not reach (the target was pulled back)
        self.align(self.spec.q_home if q_start is None else q_start)

    def align(self, q: np.ndarray, gripper: np.ndarray | None = None) -> None:
        """Start from joints ``q`` (n,) [rad], e.g. the follower's: the target becomes their TCP pose; the
        gripper starts at ``gripper`` (1,) in [0, 1] when given (else it keeps its value)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.n_joints,) or not np.all(np.isfinite(q)):
            raise LeaderError(f"align needs {self.n_joints} finite joint positions, got {q.tolist()}")
        self.q = np.clip(q, self.spec.q_min, self.spec.q_max)
        self.target = self.kin.fk(self.q)[0]
        if gripper is not None:
            g = np.asarray(gripper, dtype=np.float64).reshape(-1)
            if g.shape != (1,) or not np.isfinite(g[0]):
                raise LeaderError(f"align needs one finite gripper value, got {g.tolist()}")
            self.gripper = float(np.clip(g[0], 0.0, 1.0))

    def connect(self) -> None:
        self.source.connect()

    def close(self) -> None:
        self.source.close()

    def _move(self, motions: list[Motion]) -> bool:
        from dfmp.robots.kinematics import mat_to_quat_wxyz, quat_wxyz_to_mat

        dp, dr = np.zeros(3), np.zeros(3)
        for m in motions:
            dp += np.asarray(m.translate, dtype=np.float64)
            dr += np.asarray(m.rotate, dtype=np.float64)
            if m.gripper == "toggle":
                self.gripper = 0.0 if self.gripper >= 0.5 else 1.0
            elif m.gripper is not None:
                self.gripper = float(np.clip(float(m.gripper), 0.0, 1.0))
        if not (np.all(np.isfinite(dp)) and np.all(np.isfinite(dr))):
            raise LeaderError(f"non-finite motion from {type(self.source).__name__}: translate {dp.tolist()}, rotate {dr.tolist()}")
        n_p, n_r = np.linalg.norm(dp), np.linalg.norm(dr)
        if n_p > self.max_step_m:
            dp *= self.max_step_m / n_p
        if n_r > self.max_step_rad:
            dr *= self.max_step_rad / n_r
        if n_p == 0 and n_r == 0:
            return False
        R = _rotvec_matrix(dr) @ quat_wxyz_to_mat(self.target[3:])
        self.target = np.concatenate([self.target[:3] + dp, mat_to_quat_wxyz(R)])
        return True

    def read(self) -> LeaderReading:
        now = self.clock.now_ns()
        if self._move(self.source.poll(now)):
            res = self.ik.solve_full(self.q, self.target)
            self.q = res.q
            if not res.converged:
                self.unreachable += 1
                self.target = self.kin.fk(self.q)[0]  # pull the target back to what the arm reached
        return LeaderReading(now, self.q.copy(), np.array([self.gripper]))
