"""Lock-step rollout: one process, simulated time, deterministic given the seed.

::

    from dfmp.sim.rollout import rollout
    res = rollout(task, task.expert, seed=3, max_steps=task.max_steps)   # actor factory (rng -> actor)
    res = rollout(task, my_policy_actor, seed=3, max_steps=300, record=True)

Each control tick (``control_hz``, 30 by default): observe, ask the actor for (q_target, gripper),
then advance the physics to the tick's end (500 Hz steps; 16 or 17 per tick so that tick k ends at
exactly round((k + 1) · 500 / 30) steps). The episode ends after `max_steps` ticks, or earlier once
``task.success()`` has held for `settle_ticks` consecutive ticks.

With ``robot_path=True`` the tick's target does not go to the actuators directly: it goes through the
robot node's :class:`~dfmp.robots.driver.SafeDriver` over the sim backend (:func:`sim_robot`: safety layer +
ruckig interpolation within the spec's velocity / acceleration / jerk limits, one physics step per driver
cycle), the path ``dfmp collect --fast`` records through and a live ``dfmp deploy --sim`` drives. Without it
the arm follows each target at the PD actuators' speed, faster than the interpolated arm the data shows.

`actor` is either an object with ``act(obs, t_s)`` (see :class:`dfmp.sim.expert.Actor`) or a factory
``f(rng) -> actor`` called after ``task.reset(seed)`` with ``np.random.default_rng([seed, 1])``
(``task.expert`` is such a factory). An actor with a ``reset(seed)`` method has it called.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dfmp.sim.errors import SimError
from dfmp.sim.expert import Actor
from dfmp.sim.tasks.base import Task


class WorldClock:
    """The sim world's time as a :class:`dfmp.clock.Clock` (sleeping is not possible: time moves with the physics)."""

    def __init__(self, world: Any) -> None:
        self.world = world

    def now_ns(self) -> int:
        return int(self.world.time_ns)

    def sleep_until_ns(self, t_ns: int) -> None:
        raise SimError("lock-step time moves with the physics, not by sleeping")


def sim_robot(task: Task, safety: Any = None) -> Any:
    """The task's world behind ``SafeDriver(SimDriver(world), safety)`` on the world's clock, as the live sim
    node drives it (connect after each reset); ``safety``: a ``SafetyConfig`` (None: its defaults)."""
    from dfmp.robots.driver import SafeDriver
    from dfmp.robots.drivers.sim import SimDriver

    return SafeDriver(SimDriver(task.world), safety, clock=WorldClock(task.world))


@dataclass(frozen=True)
class RolloutResult:
    """Outcome of one episode.

    Attributes:
        success: ``task.success()`` at the end.
        mode: ``task.mode()`` at the end (None if no mode showed).
        steps: control ticks run.
        seed: the episode seed.
        expert_mode: the mode the actor said it chose, if it has a ``mode`` attribute.
        stage: ``task.stage()`` at the end: the furthest of the task's milestones reached (None without).
        frames: per camera, (T, H, W, 3) uint8 (only with ``record=True`` and cameras).
        states: (T, D_o) observed ``state`` per tick (only with ``record=True``).
        actions: (T, D_a) per tick in the spec's joint-space action layout, per arm
            ``[q_arm (n_arm,) [rad], gripper]`` concatenated over arms (only with ``record=True``).
    """

    success: bool
    mode: str | None
    steps: int
    seed: int
    expert_mode: str | None = None
    stage: str | None = None
    frames: dict[str, np.ndarray] = field(default_factory=dict)
    states: np.ndarray | None = None
    actions: np.ndarray | None = None


def rollout(
    task: Task,
    actor: Actor | Callable[[np.random.Generator], Actor],
    seed: int,
    max_steps: int | None = None,
    control_hz: float = 30.0,
    *,
    record: bool = False,
    settle_ticks: int = 10,
    robot_path: bool = False,
    safety: Any = None,
) -> RolloutResult:
    """Run one lock-step episode (see the module docstring); ``safety``: the robot path's ``SafetyConfig``."""
    max_steps = task.max_steps if max_steps is None else int(max_steps)
    if max_steps < 1:
        raise SimError(f"max_steps must be >= 1, got {max_steps}")
    if not 0 < control_hz <= task.world.physics_hz:
        raise SimError(f"control_hz must be in (0, {task.world.physics_hz}], got {control_hz}")
    obs = task.reset(seed)
    robot = None
    if robot_path:
        robot = sim_robot(task, safety)
        robot.connect()
    if not hasattr(actor, "act"):
        actor = actor(np.random.default_rng([seed, 1]))
    if hasattr(actor, "reset"):
        actor.reset(seed)
    ratio = task.world.physics_hz / control_hz
    frames: dict[str, list[np.ndarray]] = {c: [] for c in task.cameras} if record else {}
    states, actions = [], []
    held, done_at, k = 0, 0, 0
    for k in range(max_steps):
        t_s = k / control_hz
        q, g = actor.act(obs, t_s)
        if record:
            states.append(obs["state"])
            actions.append(task.robot.join_action(q, g))
            for c in frames:
                frames[c].append(obs[f"images/{c}"])
        n = round((k + 1) * ratio) - round(k * ratio)
        if robot is None:
            task.world.step_control(q, g, n)
        else:
            robot.command(q, g, source="rollout")
            for _ in range(n):
                robot.step()
        obs = task.observation()
        held = held + 1 if task.success() else 0
        if held >= settle_ticks:
            break
    done_at = k + 1
    return RolloutResult(
        success=task.success(),
        mode=task.mode(),
        steps=done_at,
        seed=seed,
        expert_mode=getattr(actor, "mode", None),
        stage=task.stage(),
        frames={c: np.stack(v) for c, v in frames.items() if v},
        states=np.stack(states) if record else None,
        actions=np.stack(actions) if record else None,
    )
