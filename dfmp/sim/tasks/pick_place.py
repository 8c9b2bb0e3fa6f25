"""pick_place: pick a block from a random spot on the table and drop it in a fixed bin.

Layout (world = robot frame, table top z = 0): a 4 cm cube placed uniformly in
x ∈ [0.42, 0.58] m, y ∈ [−0.20, 0.00] m (yaw 0); an open bin (inner 15 × 15 cm, walls 6 cm) centred
at (0.50, 0.22) m. ``state`` = q (n,), gripper (1,), block xyz (3,) [m], block quaternion wxyz (4,).

Success: the block rests inside the bin's walls and no finger touches it (released).
Modes (the grasp): ``yaw0`` — fingers closing along the arm's home yaw; ``yaw90`` — turned 90°.
The mode is measured, not told: the TCP yaw when the block first leaves the table in the fingers.
The expert picks either with probability 1/2.
"""

from __future__ import annotations

from typing import ClassVar

import mujoco
import numpy as np

from dfmp.robots.mjcf import FINGER_JOINTS
from dfmp.sim.expert import Waypoint, WaypointExpert
from dfmp.sim.scene import add_box
from dfmp.sim.tasks.base import Task, register_task

BLOCK_HALF_M = 0.02
BLOCK_X_RANGE_M = (0.42, 0.58)
BLOCK_Y_RANGE_M = (-0.20, 0.0)
BIN_XY_M = (0.50, 0.22)
BIN_INNER_HALF_M = 0.075
BIN_WALL_HEIGHT_M = 0.06
BIN_WALL_HALF_THICK_M = 0.005
HOVER_Z_M = 0.15
GRASP_Z_M = 0.022
RELEASE_Z_M = 0.10


@register_task("pick_place")
class PickPlace(Task):
    modes: ClassVar[tuple[str, ...]] = ("yaw0", "yaw90")
    max_steps: ClassVar[int] = 300
    state_layout: ClassVar[tuple[str, ...]] = ("q", "gripper", "block_xyz", "block_quat_wxyz")

    def _add_objects(self, scene: mujoco.MjSpec) -> None:
        block = scene.worldbody.add_body(name="block", pos=[0.5, -0.1, BLOCK_HALF_M])
        block.add_freejoint(name="block_free")
        h = BLOCK_HALF_M
        add_box(block, "block", (h, h, h), (0, 0, 0), (0.85, 0.15, 0.1, 1), mass=0.05, condim=4)
        bin_ = scene.worldbody.add_body(name="bin", pos=[BIN_XY_M[0], BIN_XY_M[1], 0.0])
        t, hi, hz = BIN_WALL_HALF_THICK_M, BIN_INNER_HALF_M, BIN_WALL_HEIGHT_M / 2
        rgba = (0.2, 0.35, 0.75, 1)
        add_box(bin_, "bin_floor", (hi + 2 * t, hi + 2 * t, t), (0, 0, t), rgba)
        for name, pos, size in (
            ("bin_wall_px", (hi + t, 0, hz), (t, hi + 2 * t, hz)),
            ("bin_wall_nx", (-hi - t, 0, hz), (t, hi + 2 * t, hz)),
            ("bin_wall_py", (0, hi + t, hz), (hi, t, hz)),
            ("bin_wall_ny", (0, -hi - t, hz), (hi, t, hz)),
        ):
            add_box(bin_, name, size, pos, rgba)

    def _bind(self) -> None:
        w = self.world
        self._block_body = w.model.body("block").id
        self._block_geoms = w.geom_ids(["block"])
        self._table_geoms = w.geom_ids(["table"])
        self._finger_geoms = [w.geom_ids([f"{self.robot.arms[0].prefix}{f}_pad"]) for f in FINGER_JOINTS]
        self._block_qadr = w.model.jnt_qposadr[w.model.joint("block_free").id]

    def _reset(self, rng: np.random.Generator) -> None:
        self.world.reset()
        x = rng.uniform(*BLOCK_X_RANGE_M)
        y = rng.uniform(*BLOCK_Y_RANGE_M)
        a = self._block_qadr
        self.world.data.qpos[a : a + 7] = [x, y, BLOCK_HALF_M, 1, 0, 0, 0]

    def block_pose(self) -> np.ndarray:
        """(7,) block xyz [m] + wxyz."""
        d = self.world.data
        return np.concatenate([d.xpos[self._block_body], d.xquat[self._block_body]])

    def _object_state(self) -> np.ndarray:
        return self.block_pose()

    def _held(self) -> bool:
        w = self.world
        return all(w.in_contact(f, self._block_geoms) for f in self._finger_geoms)

    def _monitor(self) -> None:
        if self._mode is None and self.world.data.xpos[self._block_body][2] > BLOCK_HALF_M + 0.02 and self._held():
            d = (self.tcp_yaw() - self.home_yaw) % np.pi
            self._mode = "yaw0" if min(d, np.pi - d) < np.pi / 4 else "yaw90"

    def success(self) -> bool:
        p = self.world.data.xpos[self._block_body]
        inside = bool(
            np.all(np.abs(p[:2] - np.array(BIN_XY_M)) < BIN_INNER_HALF_M) and p[2] < BIN_WALL_HEIGHT_M
        )
        touching = any(self.world.in_contact(f, self._block_geoms) for f in self._finger_geoms)
        return inside and not touching

    def expert(self, rng: np.random.Generator) -> WaypointExpert:
        mode = self.modes[int(rng.integers(2))]
        yaw = self.home_yaw + (0.0 if mode == "yaw0" else np.pi / 2)
        bx, by, _ = self.block_pose()[:3]
        start = Waypoint(tuple(self.tcp_xyz()), self.home_yaw, 0.0, 1.0)
        hover = (bx, by, HOVER_Z_M)
        above_bin = (BIN_XY_M[0], BIN_XY_M[1], HOVER_Z_M)
        points = [
            Waypoint(hover, yaw, 0.0, 1.6),
            Waypoint((bx, by, GRASP_Z_M), yaw, 0.0, 1.0),
            Waypoint((bx, by, GRASP_Z_M), yaw, 1.0, 0.5),
            Waypoint((bx, by, GRASP_Z_M), yaw, 1.0, 0.3),
            Waypoint(hover, yaw, 1.0, 0.9),
            Waypoint(above_bin, yaw, 1.0, 1.4),
            Waypoint((BIN_XY_M[0], BIN_XY_M[1], RELEASE_Z_M), yaw, 1.0, 0.6),
            Waypoint((BIN_XY_M[0], BIN_XY_M[1], RELEASE_Z_M), yaw, 0.0, 0.3),
            Waypoint((BIN_XY_M[0], BIN_XY_M[1], RELEASE_Z_M), yaw, 0.0, 0.4),
            Waypoint(above_bin, yaw, 0.0, 0.6),
        ]
        return WaypointExpert(self.ik, self.world.q(), start, points, mode)
