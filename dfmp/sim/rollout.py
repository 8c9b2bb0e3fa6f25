"""Lock-step rollout: one process, simulated time, deterministic given the seed.

::

    from dfmp.sim.rollout import rollout
    res = rollout(task, task.expert, seed=3, max_steps=task.max_steps)   # actor factory (rng -> actor)
    res = rollout(task, my_policy_actor, seed=3, max_steps=300, record=True)

Each control tick (``control_hz``, 30 by default): observe, ask the actor for (q_target, gripper),
then advance the physics to the tick's end (500 Hz steps; 16 or 17 per tick so that tick k ends at
exactly round((k + 1) · 500 / 30) steps). The episode ends after `max_steps` ticks, or earlier once
``task.success()`` has held for `settle_ticks` consecutive ticks.

`actor` is either an object with ``act(obs, t_s)`` (see :class:`dfmp.sim.expert.Actor`) or a factory
``f(rng) -> actor`` called after ``task.reset(seed)`` with ``np.random.default_rng([seed, 1])``
(``task.expert`` is such a factory). An actor with a ``reset(seed)`` method has it called.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dfmp.sim.errors import SimError
from dfmp.sim.expert import Actor
from dfmp.sim.tasks.base import Task


@dataclass(frozen=True)
class RolloutResult:
    """Outcome of one episode.

    Attributes:
        success: ``task.success()`` at the end.
        mode: ``task.mode()`` at the end (None if no mode showed).
        steps: control ticks run.
        seed: the episode seed.
        expert_mode: the mode the actor said it chose, if it has a ``mode`` attribute.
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
) -> RolloutResult:
    """Run one lock-step episode (see the module docstring)."""
    max_steps = task.max_steps if max_steps is None else int(max_steps)
    if max_steps < 1:
        raise SimError(f"max_steps must be >= 1, got {max_steps}")
    if not 0 < control_hz <= task.world.physics_hz:
        raise SimError(f"control_hz must be in (0, {task.world.physics_hz}], got {control_hz}")
    obs = task.reset(seed)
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
        task.world.step_control(q, g, n)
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
        frames={c: np.stack(v) for c, v in frames.items() if v},
        states=np.stack(states) if record else None,
        actions=np.stack(actions) if record else None,
    )
