"""Scripted experts: a top-down TCP path through waypoints, turned into joint targets by IK at 30 Hz.

An expert acts through the same interface as a human leader: at each control tick it returns joint
targets (n_total,) [rad] and gripper commands (n_arms,) in [0, 1]; a multi-arm expert follows one
:class:`WaypointPath` per arm and solves IK for all arms at once. Its plan is made when it is built (from
the task state after ``reset``); :meth:`WaypointExpert.act` looks up the TCP pose for time ``t_s``
on a minimum-jerk path and solves IK warm-started from its previous answer, so its targets are
smooth and deterministic. A :class:`Replan` looks once more: at its time the expert hands the
observation to a function that returns new paths (the same up to that time, so the motion stays
smooth), as a person would look where a placed object actually ended up before reaching for it.

TCP orientations are "top-down": the approach axis (TCP z) points to -z of the world, rotated by a
yaw [rad] about the vertical: ``R = diag(1, -1, -1) @ Rz(yaw)``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from dfmp.robots.ik import IKSolver
from dfmp.robots.kinematics import mat_to_quat_wxyz
from dfmp.sim.errors import SimError

_R_DOWN = np.diag([1.0, -1.0, -1.0])


class Actor(Protocol):
    """Anything that drives a task: a scripted expert, a human leader, a policy."""

    def act(self, obs: dict[str, np.ndarray], t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Joint targets (n,) [rad] and gripper commands (g,) in [0, 1] for time `t_s` [s] since reset."""
        ...


def top_down_rotation(yaw_rad: float) -> np.ndarray:
    """(3, 3) TCP rotation with the approach axis pointing down, turned by `yaw_rad` about the vertical."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return _R_DOWN @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def top_down_pose(xyz: Sequence[float], yaw_rad: float) -> np.ndarray:
    """(7,) xyz [m] + wxyz of a top-down TCP pose."""
    return np.concatenate([np.asarray(xyz, dtype=np.float64), mat_to_quat_wxyz(top_down_rotation(yaw_rad))])


def yaw_of(R: np.ndarray) -> float:
    """Yaw [rad] of a (nearly) top-down TCP rotation (inverse of :func:`top_down_rotation`)."""
    M = _R_DOWN @ R
    return float(np.arctan2(M[1, 0], M[0, 0]))


def min_jerk(tau: float) -> float:
    """Minimum-jerk blend 10τ³ − 15τ⁴ + 6τ⁵ for τ in [0, 1] (clipped)."""
    t = min(max(tau, 0.0), 1.0)
    return t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


@dataclass(frozen=True)
class Waypoint:
    """A TCP goal reached `duration_s` [s] after the previous one.

    Attributes:
        xyz: (3,) TCP position [m] in the world frame.
        yaw_rad: top-down yaw [rad].
        gripper: gripper command in [0, 1] at arrival (blended linearly along the segment).
        duration_s: time from the previous waypoint [s] (> 0).
    """

    xyz: tuple[float, float, float]
    yaw_rad: float
    gripper: float
    duration_s: float

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise SimError(f"waypoint duration_s must be > 0 [s], got {self.duration_s}")
        if not 0.0 <= self.gripper <= 1.0:
            raise SimError(f"waypoint gripper must be in [0, 1], got {self.gripper}")


class WaypointPath:
    """One arm's path: a start and the waypoints after it, minimum-jerk in position and yaw between them.

    After its last waypoint the path holds that pose (so arms whose paths end at different times
    simply wait).
    """

    def __init__(self, start: Waypoint, waypoints: Sequence[Waypoint]) -> None:
        if not waypoints:
            raise SimError("a waypoint path needs at least one waypoint after its start")
        self._points = [start, *waypoints]
        self._t_end = np.cumsum([0.0] + [w.duration_s for w in waypoints])

    @property
    def duration_s(self) -> float:
        """Time [s] at which the last waypoint is reached."""
        return float(self._t_end[-1])

    def reference(self, t_s: float) -> tuple[np.ndarray, float, float]:
        """TCP position (3,) [m], yaw [rad] and gripper command at time `t_s` [s]."""
        i = int(np.searchsorted(self._t_end, t_s, side="right"))
        if i >= len(self._points):
            w = self._points[-1]
            return np.array(w.xyz), w.yaw_rad, w.gripper
        a, b = self._points[i - 1], self._points[i]
        tau = (t_s - self._t_end[i - 1]) / b.duration_s
        s = min_jerk(tau)
        xyz = (1 - s) * np.array(a.xyz) + s * np.array(b.xyz)
        g = a.gripper + min(max(tau, 0.0), 1.0) * (b.gripper - a.gripper)
        return xyz, (1 - s) * a.yaw_rad + s * b.yaw_rad, g


@dataclass(frozen=True)
class Replan:
    """At ``at_s`` [s] (the first tick at or after it) replace the paths by ``paths(obs)``.

    ``paths`` gets the observation dict of that tick and returns one :class:`WaypointPath` per arm, each
    equal to the old one before ``at_s``; it returns None (the plan is kept) when the observation does
    not hold what it needs (a live leader that sees no state).
    """

    at_s: float
    paths: Callable[[dict[str, np.ndarray]], Sequence[WaypointPath] | None]


class WaypointExpert:
    """Follows one minimum-jerk top-down path per arm, one IK solve (all arms) per tick.

    ``WaypointExpert(ik, q, start, waypoints, mode)`` drives a single arm;
    :meth:`from_paths` takes one :class:`WaypointPath` per arm of ``ik.spec`` (in the spec's arm order).
    """

    def __init__(self, ik: IKSolver, q_start: np.ndarray, start: Waypoint, waypoints: Sequence[Waypoint], mode: str) -> None:
        if ik.spec.n_arms != 1:
            raise SimError(f"WaypointExpert(start, waypoints) drives one arm, robot {ik.spec.name!r} has "
                           f"{ik.spec.n_arms}; use WaypointExpert.from_paths with one path per arm")
        self._setup(ik, q_start, (WaypointPath(start, waypoints),), mode)

    @classmethod
    def from_paths(cls, ik: IKSolver, q_start: np.ndarray, paths: Sequence[WaypointPath], mode: str,
                   replan: Replan | None = None) -> WaypointExpert:
        """An expert with one path per arm (``len(paths) == ik.spec.n_arms``); q_start (n_total,) [rad]."""
        if len(paths) != ik.spec.n_arms:
            raise SimError(f"robot {ik.spec.name!r} has {ik.spec.n_arms} arms, got {len(paths)} waypoint paths")
        self = cls.__new__(cls)
        self._setup(ik, q_start, tuple(paths), mode, replan)
        return self

    def _setup(self, ik: IKSolver, q_start: np.ndarray, paths: tuple[WaypointPath, ...], mode: str,
               replan: Replan | None = None) -> None:
        self.ik = ik
        self.mode = mode
        self.paths = paths
        self.replan = replan
        self.replanned = False
        """Whether the :class:`Replan` ran on an observation (False while pending, or when it kept the plan)."""
        self._q = np.asarray(q_start, dtype=np.float64).copy()

    @property
    def duration_s(self) -> float:
        """Time [s] at which the last arm reaches its last waypoint."""
        return max(p.duration_s for p in self.paths)

    def reference(self, t_s: float, arm: int = 0) -> tuple[np.ndarray, float, float]:
        """Arm `arm`'s TCP position (3,) [m], yaw [rad] and gripper command at time `t_s` [s]."""
        return self.paths[arm].reference(t_s)

    def act(self, obs: dict[str, np.ndarray], t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Joint targets (n_total,) [rad] and grippers (n_arms,) for time `t_s` [s]."""
        if self.replan is not None and t_s >= self.replan.at_s:
            new = self.replan.paths(obs) if obs is not None else None
            self.replan = None  # once
            if new is not None:
                if len(new) != len(self.paths):
                    raise SimError(f"a replan returned {len(new)} paths for {len(self.paths)} arms")
                self.paths, self.replanned = tuple(new), True
        refs = [p.reference(t_s) for p in self.paths]
        targets = np.stack([top_down_pose(xyz, yaw) for xyz, yaw, _ in refs])
        self._q = self.ik.solve(self._q, targets)
        return self._q.copy(), np.array([g for _, _, g in refs])
