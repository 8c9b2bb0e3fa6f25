"""Scripted leader: a sim task's expert playing the part of the human on the leader arm.

The expert comes from ``dfmp.sim.tasks.make_task(name).expert(rng)`` and is asked
``act(obs, t_s) -> (q (n,) [rad], gripper (g,) or float in [0, 1])``. The caller feeds the latest
observation with :meth:`ScriptedLeader.observe` (lock-step: once per control tick), so the leader
itself does no I/O and can run in one process with the sim.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dfmp.clock import NS_PER_S, Clock, WallClock
from dfmp.collect.errors import LeaderError
from dfmp.collect.leaders.base import Leader, LeaderReading, register_leader


@register_leader("scripted")
class ScriptedLeader(Leader):
    """Wraps an expert object with ``act(obs, t_s)``.

    Built from a task name, it keeps its own copy of the task: :meth:`start_episode` resets it to the
    episode's seed (the same placement as the sim robot's) and plays that episode's expert.

    Args:
        expert: the policy to play; or None with ``task`` given to build the task's expert.
        task: sim task name (used when ``expert`` is None); ``seed`` seeds its rng.
        robot: the robot the task is built for (with ``task``).
        n_joints, n_grippers: sizes of the readings (checked on every read).
        clock: time base; ``t_s`` given to the expert is seconds since :meth:`reset`.
    """

    def __init__(
        self,
        expert: Any | None = None,
        task: str | None = None,
        seed: int = 0,
        n_joints: int | None = None,
        n_grippers: int = 1,
        clock: Clock | None = None,
        robot: str = "ur5",
    ) -> None:
        self.task = None
        if expert is None:
            if task is None:
                raise LeaderError("ScriptedLeader needs an expert or a task name")
            from dfmp.sim.tasks import make_task

            self.task = make_task(task, robot=robot)
            self.task.reset(seed)
            expert = self.task.expert(np.random.default_rng(seed))
            n_joints = self.task.robot.n_joints if n_joints is None else n_joints
            n_grippers = self.task.robot.n_arms
        if not hasattr(expert, "act"):
            raise LeaderError(f"expert {expert!r} has no act(obs, t_s) method")
        self.expert = expert
        self.clock = clock or WallClock()
        self.n_joints = n_joints if n_joints is not None else -1
        self.n_grippers = n_grippers
        self._obs: Any = None
        self._t0_ns = self.clock.now_ns()

    def reset(self, expert: Any | None = None) -> None:
        """Restart the expert's time at the clock's now (and swap in a new expert if given)."""
        if expert is not None:
            self.expert = expert
        self._t0_ns = self.clock.now_ns()
        self._obs = None

    lockstep = True
    needs_sim = True
    streams_between_episodes = False

    @classmethod
    def options(cls, robot: str, task: str, port: str) -> dict[str, Any]:
        return {"task": task, "robot": robot}

    def start_episode(self, seed: int) -> dict[str, Any]:
        """Reset the own task copy to ``seed`` and play its expert (seeded ``[seed, 1]``); -> duration and mode."""
        if self.task is None:
            return {}
        self.task.reset(seed)
        expert = self.task.expert(np.random.default_rng([seed, 1]))
        self.reset(expert)
        return {"duration_s": float(getattr(expert, "duration_s", 0.0)), "mode": getattr(expert, "mode", None)}

    def close(self) -> None:
        if self.task is not None:
            self.task.close()

    def observe(self, obs: Any) -> None:
        """Give the expert the latest observation (the sim's obs dict or whatever it expects)."""
        self._obs = obs

    def read(self) -> LeaderReading:
        now = self.clock.now_ns()
        q, g = self.expert.act(self._obs, (now - self._t0_ns) / NS_PER_S)
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        g = np.atleast_1d(np.asarray(g, dtype=np.float64)).reshape(-1)
        if self.n_joints < 0:
            self.n_joints = q.shape[0]
        if q.shape[0] != self.n_joints or g.shape[0] != self.n_grippers:
            raise LeaderError(
                f"expert returned q {q.shape} and gripper {g.shape}; expected ({self.n_joints},) and ({self.n_grippers},)"
            )
        return LeaderReading(now, q, np.clip(g, 0.0, 1.0))
