"""Task registry: ``make_task(name, robot=..., cameras=..., image_size=...)`` and ``TASKS``.

Each task class carries its own ``name``; the registry is built from the list of classes, so a name
is written once::

    task = make_task("pick_place", robot="ur5", cameras=("front",), image_size=(96, 96))
    obs = task.reset(seed=0)
"""

from __future__ import annotations

from collections.abc import Sequence

from robots.spec import RobotSpec
from sim.errors import UnknownTaskError
from sim.tasks.avoid import Avoid
from sim.tasks.base import Task
from sim.tasks.pick_place import PickPlace

_TASK_CLASSES: tuple[type[Task], ...] = (PickPlace, Avoid)
TASKS: dict[str, type[Task]] = {cls.name: cls for cls in _TASK_CLASSES}


def make_task(
    name: str, robot: str | RobotSpec = "ur5", cameras: Sequence[str] = (), image_size: tuple[int, int] = (96, 96)
) -> Task:
    """Build the registered task `name` for `robot`; unknown names raise :class:`UnknownTaskError`."""
    try:
        cls = TASKS[name]
    except KeyError:
        raise UnknownTaskError(f"unknown task {name!r}; registered: {', '.join(sorted(TASKS))}") from None
    return cls(robot=robot, cameras=cameras, image_size=image_size)


__all__ = ["TASKS", "Task", "make_task"]
