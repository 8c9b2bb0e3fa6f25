"""Task base: a scene with objects, ``reset(seed)``, observations, ``success()``, ``mode()``, an expert.

A task owns a :class:`~dfmp.sim.world.SimWorld` (``task.world``) and watches it through a monitor (called
after every step call) to record what happened: touches, grasps, which way the arm went, and how far along
its ``stages`` (the milestones of a success, in order) the episode came: ``stage()`` names the furthest one
reached, so an evaluation can say where its failed episodes stopped.

Observation dict (numpy, float64 unless noted):

- ``"state"``: (D_o,) = joint positions (n_total,) [rad] (arms in spec order), gripper closures
  (n_arms,) in [0, 1], then the task's object state (see each task's ``state_layout``);
- ``"images/<camera>"``: (H, W, 3) uint8 for each camera asked for at construction.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar

import mujoco
import numpy as np

from dfmp.registry import Registry
from dfmp.robots.ik import IKSolver
from dfmp.robots.spec import RobotSpec, get_robot_spec
from dfmp.sim.errors import SimError, UnknownTaskError
from dfmp.sim.expert import WaypointExpert, yaw_of
from dfmp.sim.scene import build_scene
from dfmp.sim.world import SimWorld

TASKS: Registry[type[Task]] = Registry("task", error=UnknownTaskError, package="dfmp.sim.tasks", skip=("base",))
"""Task classes by name, filled by :func:`register_task` on each task's class."""
register_task = TASKS.register


class Task(ABC):
    """One task for a robot with ``n_arms`` arms. Subclasses set ``name``, ``modes``, ``max_steps`` and the hooks.

    ``n_arms`` (1 by default) is how many arms the task is written for; a robot with another count is
    refused at construction. Per-arm helpers take the arm's index in the spec (``tcp_xyz(1)``).
    """

    name: ClassVar[str]
    modes: ClassVar[tuple[str, ...]]
    stages: ClassVar[tuple[str, ...]] = ()
    """The milestones of a success in order (none by default); a subclass marks each with :meth:`_reach`."""
    max_steps: ClassVar[int]  # control ticks per episode at control_hz
    control_hz: ClassVar[float] = 30.0
    n_arms: ClassVar[int] = 1

    def __init__(self, robot: str | RobotSpec = "ur5", cameras: Sequence[str] = (), image_size: tuple[int, int] = (96, 96)) -> None:
        self.robot = get_robot_spec(robot) if isinstance(robot, str) else robot
        if self.robot.n_arms != self.n_arms:
            kind = "single-arm" if self.n_arms == 1 else f"{self.n_arms}-arm"
            raise SimError(f"task {self.name!r} is {kind}; robot {self.robot.name!r} has {self.robot.n_arms} arms")
        if len(image_size) != 2 or min(image_size) < 8:
            raise SimError(f"image_size must be (H, W) with both >= 8 px, got {image_size}")
        self.cameras = tuple(cameras)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        scene = build_scene(self.robot, self.cameras)
        self._add_objects(scene)
        self.world = SimWorld(scene.compile(), self.robot)
        vis = self.world.model.vis.global_
        if self.cameras and (self.image_size[0] > vis.offheight or self.image_size[1] > vis.offwidth):
            raise SimError(f"image size {self.image_size[0]}x{self.image_size[1]} (HxW) exceeds MuJoCo's offscreen "
                           f"framebuffer of {vis.offheight}x{vis.offwidth}; use at most that")
        self.ik = IKSolver(self.robot)
        self.world.add_monitor(lambda _w: self._monitor())
        self.world.reset()
        self.home_yaws = tuple(self.tcp_yaw(k) for k in range(self.n_arms))
        self.home_yaw = self.home_yaws[0]
        self._mode: str | None = None
        self._stage = -1
        self._bind()

    # ------------------------------------------------------------------ episode

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        """Start an episode: physics to t = 0, objects placed from `seed`; returns the first observation."""
        rng = np.random.default_rng(seed)
        self._mode = None
        self._stage = -1
        self._reset(rng)
        mujoco.mj_forward(self.world.model, self.world.data)
        return self.observation()

    def observation(self) -> dict[str, np.ndarray]:
        """See the module docstring."""
        state = np.concatenate([self.world.q(), self.world.gripper(), self._object_state()])
        obs = {"state": state}
        for cam in self.cameras:
            obs[f"images/{cam}"] = self.world.render(cam, self.image_size)
        return obs

    def object_state(self) -> np.ndarray:
        """The task part of ``observation()["state"]`` (after q and gripper; see ``state_layout``), without rendering."""
        return self._object_state()

    def mode(self) -> str | None:
        """The mode this episode has shown so far (one of ``modes``), or None if not yet decided."""
        return self._mode

    def stage(self) -> str | None:
        """The furthest of ``stages`` this episode has reached, or None (none reached, or a task without stages)."""
        return self.stages[self._stage] if self._stage >= 0 else None

    def _reach(self, stage: str) -> None:
        """Mark ``stage`` (one of ``stages``) reached; an earlier one never takes back a later one."""
        self._stage = max(self._stage, self.stages.index(stage))

    @property
    def obs_dim(self) -> int:
        """D_o, the length of ``observation()["state"]``."""
        return self.robot.n_joints + self.robot.n_arms + len(self._object_state())

    def tcp_xyz(self, arm: int = 0) -> np.ndarray:
        """(3,) TCP position [m] of arm `arm` in the world frame."""
        return self.world.data.site_xpos[self.world.ee_site_ids[arm]].copy()

    def tcp_yaw(self, arm: int = 0) -> float:
        """Top-down yaw [rad] of arm `arm`'s TCP (see :func:`dfmp.sim.expert.yaw_of`)."""
        return yaw_of(self.world.data.site_xmat[self.world.ee_site_ids[arm]].reshape(3, 3))

    def close(self) -> None:
        self.world.close()

    # ------------------------------------------------------------------ hooks

    @abstractmethod
    def _add_objects(self, scene: mujoco.MjSpec) -> None:
        """Add the task's bodies to the scene spec before it compiles."""

    @abstractmethod
    def _bind(self) -> None:
        """Look up ids in the compiled world once (called at the end of construction)."""

    @abstractmethod
    def _reset(self, rng: np.random.Generator) -> None:
        """Reset the world and place objects (the world is reset by the subclass)."""

    @abstractmethod
    def _object_state(self) -> np.ndarray:
        """Task part of ``state``."""

    @abstractmethod
    def _monitor(self) -> None:
        """Called after every world step call: record touches, grasps, modes."""

    @abstractmethod
    def success(self) -> bool:
        """True when the task is achieved now."""

    @abstractmethod
    def expert(self, rng: np.random.Generator) -> WaypointExpert:
        """A scripted expert for the current episode (call after ``reset``); picks its mode from `rng`."""


def object_names(task: Any) -> tuple[str, ...]:
    """Names of the task's object-state entries, from its ``state_layout`` (e.g. block_xyz -> 3 names)."""
    n_obj = task.obs_dim - task.robot.n_joints - task.robot.n_arms
    names: list[str] = []
    for part in getattr(task, "state_layout", ())[2:]:
        if part.endswith("wxyz"):
            names += [f"{part[:-4]}{c}" for c in "wxyz"]
        elif part.endswith("xyz"):
            names += [f"{part[:-3]}{c}" for c in "xyz"]
        else:
            names.append(part)
    return tuple(names) if len(names) == n_obj else tuple(f"object{i}" for i in range(n_obj))
