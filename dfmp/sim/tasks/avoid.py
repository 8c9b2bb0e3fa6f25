"""avoid: move the TCP to a goal beyond an obstacle, passing it on the left or on the right.

Layout (world = robot frame, table top z = 0): a 6 × 6 × 20 cm pillar at (0.475, 0) m; the TCP
starts top-down at (0.30 ± 0.02, 0 ± 0.03, 0.10) m and must reach a goal at
(0.65 ± 0.02, 0 ± 0.03, 0.10) m. ``state`` = q (n,), gripper (1,), goal xyz (3,) [m].

Success: the TCP is within 2 cm of the goal and no robot geom has touched the pillar during the
episode. Mode: ``left`` (+y) or ``right`` (−y), the side of the TCP when it first passes the
pillar's x. The expert picks either with probability 1/2.
"""

from __future__ import annotations

from typing import ClassVar

import mujoco
import numpy as np

from dfmp.robots.errors import RobotError
from dfmp.sim.errors import SimError
from dfmp.sim.expert import Waypoint, WaypointExpert, top_down_pose
from dfmp.sim.scene import add_box
from dfmp.sim.tasks.base import Task, register_task

OBSTACLE_XY_M = (0.475, 0.0)
OBSTACLE_HALF_M = (0.03, 0.03, 0.10)
START_XYZ_M = (0.30, 0.0, 0.10)
GOAL_XYZ_M = (0.65, 0.0, 0.10)
JITTER_XY_M = (0.02, 0.03)
PASS_Y_M = 0.15
GOAL_TOL_M = 0.02


@register_task("avoid")
class Avoid(Task):
    modes: ClassVar[tuple[str, ...]] = ("left", "right")
    max_steps: ClassVar[int] = 150
    state_layout: ClassVar[tuple[str, ...]] = ("q", "gripper", "goal_xyz")

    def _add_objects(self, scene: mujoco.MjSpec) -> None:
        ox, oy = OBSTACLE_XY_M
        add_box(scene.worldbody, "obstacle", OBSTACLE_HALF_M, (ox, oy, OBSTACLE_HALF_M[2]), (0.8, 0.6, 0.1, 1))
        goal = scene.worldbody.add_body(name="goal", pos=list(GOAL_XYZ_M), mocap=True)
        goal.add_geom(
            name="goal_marker", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[GOAL_TOL_M, 0, 0], rgba=[0.1, 0.8, 0.2, 0.5],
            contype=0, conaffinity=0,
        )

    def _bind(self) -> None:
        w = self.world
        self._obstacle = w.geom_ids(["obstacle"])
        self._robot_geoms = w.body_geom_ids()
        self._goal_mocap = w.model.body_mocapid[w.model.body("goal").id]
        self.avoid_yaw = self.home_yaw + np.pi / 2  # the hand's long side along the path
        self.goal = np.array(GOAL_XYZ_M)
        self.start = np.array(START_XYZ_M)
        self.touched = False

    def _reset(self, rng: np.random.Generator) -> None:
        jx, jy = JITTER_XY_M
        self.start = np.array(START_XYZ_M) + [rng.uniform(-jx, jx), rng.uniform(-jy, jy), 0.0]
        self.goal = np.array(GOAL_XYZ_M) + [rng.uniform(-jx, jx), rng.uniform(-jy, jy), 0.0]
        try:
            res = self.ik.solve_full(self.robot.q_home, top_down_pose(self.start, self.avoid_yaw))
        except RobotError as e:
            raise SimError(f"avoid: no start configuration: {e}") from e
        if not res.converged:
            raise SimError(f"avoid: start pose {self.start} unreachable for {self.robot.name}")
        self.world.reset(q=res.q)
        self.world.data.mocap_pos[self._goal_mocap] = self.goal
        self.touched = False
        self._prev_x = float(self.start[0])

    def _object_state(self) -> np.ndarray:
        return self.goal.copy()

    def _monitor(self) -> None:
        w = self.world
        if not self.touched and w.in_contact(self._robot_geoms, self._obstacle):
            self.touched = True
        p = self.tcp_xyz()
        if self._mode is None and self._prev_x < OBSTACLE_XY_M[0] <= p[0]:
            self._mode = "left" if p[1] > OBSTACLE_XY_M[1] else "right"
        self._prev_x = float(p[0])

    def success(self) -> bool:
        return (not self.touched) and float(np.linalg.norm(self.tcp_xyz() - self.goal)) < GOAL_TOL_M

    def expert(self, rng: np.random.Generator) -> WaypointExpert:
        mode = self.modes[int(rng.integers(2))]
        side = 1.0 if mode == "left" else -1.0
        yaw = self.avoid_yaw
        z = self.start[2]
        start = Waypoint(tuple(self.tcp_xyz()), yaw, 0.0, 1.0)
        points = [
            Waypoint((self.start[0] + 0.02, side * PASS_Y_M * 0.8, z), yaw, 0.0, 0.9),
            Waypoint((OBSTACLE_XY_M[0], side * PASS_Y_M, z), yaw, 0.0, 0.8),
            Waypoint((self.goal[0] - 0.04, side * PASS_Y_M * 0.6, z), yaw, 0.0, 0.8),
            Waypoint(tuple(self.goal), yaw, 0.0, 0.9),
        ]
        return WaypointExpert(self.ik, self.world.q(), start, points, mode)
