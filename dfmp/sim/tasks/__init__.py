"""Task registry: ``make_task(name, robot=..., cameras=..., image_size=...)`` and ``TASKS``.

Each task class is registered with ``@register_task("name")`` on its definition (the name written
once); the task modules register themselves when the registry is first read::

    task = make_task("pick_place", robot="ur5", cameras=("front",), image_size=(96, 96))
    obs = task.reset(seed=0)
"""

from __future__ import annotations

from collections.abc import Sequence

from dfmp.robots.spec import RobotSpec
from dfmp.sim.tasks.base import TASKS, Task, register_task


def make_task(
    name: str, robot: str | RobotSpec = "ur5", cameras: Sequence[str] = (), image_size: tuple[int, int] = (96, 96)
) -> Task:
    """Build the registered task `name` for `robot`; unknown names raise :class:`UnknownTaskError`."""
    return TASKS.get(name)(robot=robot, cameras=cameras, image_size=image_size)


__all__ = ["TASKS", "Task", "make_task", "register_task"]
