"""cup_stack: two arms each grasp a cup; one cup is set down in the middle and the other placed into it.

Modelled on the seed paper's bimanual Cup Stacking. Needs a two-arm robot (``panda_bimanual``,
``ur5_bimanual``): arm 0 ("left", +y) and arm 1 ("right", −y), bases 0.6 m apart facing +x.

Layout (world = robot frame, table top z = 0): two identical tapered cups (open top, outer radius
2.0 cm at the base and 3.0 cm at the rim, 7 cm tall, 4 mm walls; a 12-sided ring of wall slabs on
a round floor, so one nests in the other). The left cup stands uniformly in x ∈ [0.40, 0.55],
y ∈ [0.13, 0.28] m with a random yaw, the right cup at the mirror range y ∈ [−0.28, −0.13].
The cups are stacked on a meeting point at (0.50, 0.0) m.

``state`` = q (n_total,), gripper (2,), left cup xyz (3,) [m] + wxyz (4,), right cup xyz + wxyz
(the cup pose is its base centre).

Success: one cup stands upright on the table and the other rests nested inside it (bases within
1 cm in xy, the upper base 2–5 cm above the lower one, both upright within 15°), and no finger
touches either cup (released). Stages on the way (``stage()``, for where a failed episode stopped): both cups
lifted (bases above 5 cm), the bottom cup set down (upright on the table while the other is up), the top cup
over it (bases within 1 cm in xy, less than 10 cm above it), nested. Modes (which cup ends on top): ``left_on_top`` / ``right_on_top``,
measured from the physics — the upper cup the first time the two cups are nested. The expert picks
either with probability 1/2: the arm holding the bottom cup sets it down on the meeting point and
backs away, then the other arm lowers its cup into it and lets go.

The expert varies what a policy must react to and looks before the one precise move: its meeting point
is drawn within ±3 cm of (0.50, 0.0) m and each grasp within ±4 mm of its cup's centre, and when the
top arm leaves its wait it reads the observed cup positions and lowers its cup's base over the bottom
cup's (the walls leave ~6 mm of play). The demonstrations let go 2.9 ± 0.9 mm off the axis in x (the
cup shifts in the hand on the carry). A second look over the bottom cup, moving by the bases' observed
offset before the descent, centred them (0.3 ± 0.4 mm lock-step, 1.5 mm through the collect path) and
did not help DFMP (41/100 against 52–54, BENCHMARKS section 10; its top cup still came to the rim 5–8 mm
off the axis with 5–10 mm of scatter: the error is the policy's own); a carry that missed by ±6 mm on
purpose and was corrected there (the correction shown) did not either (40/100: the policy reproduced
the miss and did not correct it). So the expert looks once. Without the first look, every
demonstration met at one fixed point with a centred grasp, and a policy, whose own grasp and set-down
are off by a few millimetres, learned to lower its cup over the point rather than over the cup. The top arm's wait is drawn on its own (within ±3 cm
of its nominal place, independent of the meeting point): a wait at a fixed offset from the meeting point told
a policy where the bottom cup would stand, and the policies trained on such data went to their own wait + the
offset and ignored the cup (moving the bottom cup ±3 cm in the observation moved the top arm's predicted
target by ≤ 1 mm), so in a rollout, where the two arms' chunks each draw a meeting point of their own, the
top cup came down up to 5 cm beside the bottom one.
"""

from __future__ import annotations

from typing import ClassVar

import mujoco
import numpy as np

from dfmp.robots.kinematics import mat_to_quat_wxyz
from dfmp.robots.mjcf import FINGER_JOINTS, WORLD_CONAFFINITY, WORLD_CONTYPE
from dfmp.sim.expert import Replan, Waypoint, WaypointExpert, WaypointPath
from dfmp.sim.scene import add_box
from dfmp.sim.tasks.base import Task, register_task

CUP_BASE_RADIUS_M = 0.020
CUP_RIM_RADIUS_M = 0.030
CUP_HEIGHT_M = 0.070
CUP_WALL_M = 0.004
CUP_SIDES = 12
CUP_MASS_KG = 0.05
CUP_X_RANGE_M = (0.40, 0.55)
CUP_Y_RANGE_M = (0.13, 0.28)  # the left cup; the right cup's range is its mirror image
MEET_XY_M = (0.50, 0.0)
MEET_JITTER_M = 0.03  # the expert's meeting point is drawn within this of MEET_XY_M, per axis
GRASP_JITTER_M = 0.004  # and each grasp within this of its cup's centre, per axis
# Where the top arm waits while the other sets its cup down: (beside the meeting point, above the carry height) [m]
# per arm model, so the hands keep the safety layer's arm-arm margin (robots/collision.py; a Panda's wrist rises
# above its hand, a UR5's does not).
WAIT_OFFSET_M = {"panda": (0.30, 0.0), "ur5": (0.18, 0.12)}
CUPS = ("cup_left", "cup_right")
CUP_RGBA = ((0.85, 0.2, 0.15, 1.0), (0.15, 0.35, 0.85, 1.0))

GRASP_DEPTH_M = 0.015  # TCP below the rim when grasping (the pads reach 1 cm past the TCP)
HOVER_Z_M = 0.16
CARRY_Z_M = 0.21
INSERT_DEPTH_M = 0.012  # the upper cup's base below the lower cup's rim when it is let go

NEST_XY_TOL_M = 0.01
NEST_DZ_M = (0.02, 0.05)
UPRIGHT_COS = float(np.cos(np.radians(15.0)))
ON_TABLE_Z_M = 0.01
LIFTED_Z_M = 0.05  # a cup's base this high is off the table (stage "both cups lifted")
OVER_DZ_M = 0.10  # the upper base less than this above the lower one, within NEST_XY_TOL_M (stage "top cup over the bottom one")


def add_cup(worldbody: mujoco.MjsBody, name: str, rgba: tuple[float, ...]) -> None:
    """A free tapered cup named `name` (body origin = base centre): a floor disc and a ring of wall slabs.

    Geoms are world-class (see :func:`dfmp.sim.scene.add_box`), named ``<name>_floor`` and ``<name>_wall<k>``.
    """
    body = worldbody.add_body(name=name, pos=[0.0, 0.0, 0.0])
    body.add_freejoint(name=f"{name}_free")
    m = CUP_MASS_KG / (CUP_SIDES + 1)
    t = CUP_WALL_M
    body.add_geom(
        name=f"{name}_floor", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[CUP_BASE_RADIUS_M, t / 2, 0], pos=[0, 0, t / 2],
        rgba=list(rgba), mass=m, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY, condim=4,
    )
    taper = np.arctan2(CUP_RIM_RADIUS_M - CUP_BASE_RADIUS_M, CUP_HEIGHT_M)
    slant = CUP_HEIGHT_M / np.cos(taper)
    r_mid = (CUP_BASE_RADIUS_M + CUP_RIM_RADIUS_M) / 2 - t / 2 * np.cos(taper)  # slab centre: outer face on the cone
    half_width = CUP_RIM_RADIUS_M * np.tan(np.pi / CUP_SIDES)  # the ring is closed at the rim, overlapping below
    for k in range(CUP_SIDES):
        th = 2 * np.pi * k / CUP_SIDES
        # slab frame: x radial (thickness), y tangential (width), z along the wall, leaning out by `taper`
        g = add_box(
            body, f"{name}_wall{k}", (t / 2, half_width, slant / 2),
            (r_mid * np.cos(th), r_mid * np.sin(th), CUP_HEIGHT_M / 2), rgba, mass=m, condim=4,
        )
        g.quat = list(mat_to_quat_wxyz(_rot_z(th) @ _rot_y(taper)))


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@register_task("cup_stack")
class CupStack(Task):
    modes: ClassVar[tuple[str, ...]] = ("left_on_top", "right_on_top")
    stages: ClassVar[tuple[str, ...]] = ("both cups lifted", "bottom cup set down", "top cup over the bottom one", "nested")
    max_steps: ClassVar[int] = 360
    n_arms: ClassVar[int] = 2
    state_layout: ClassVar[tuple[str, ...]] = (
        "q", "gripper", "cup_left_xyz", "cup_left_quat_wxyz", "cup_right_xyz", "cup_right_quat_wxyz",
    )

    def _add_objects(self, scene: mujoco.MjSpec) -> None:
        for name, rgba in zip(CUPS, CUP_RGBA, strict=True):
            add_cup(scene.worldbody, name, rgba)

    def _bind(self) -> None:
        w, m = self.world, self.world.model
        self._cup_body = [m.body(c).id for c in CUPS]
        self._cup_qadr = [m.jnt_qposadr[m.joint(f"{c}_free").id] for c in CUPS]
        self._cup_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in self._cup_body])
        self._lifted = [False, False]
        self._finger_geoms = np.concatenate(
            [w.geom_ids([f"{a.prefix}{f}_pad" for f in FINGER_JOINTS]) for a in self.robot.arms]
        )

    def _reset(self, rng: np.random.Generator) -> None:
        self.world.reset()
        self._lifted = [False, False]
        for k, side in enumerate((1.0, -1.0)):
            x = rng.uniform(*CUP_X_RANGE_M)
            y = side * rng.uniform(*CUP_Y_RANGE_M)
            yaw = rng.uniform(-np.pi, np.pi)
            a = self._cup_qadr[k]
            self.world.data.qpos[a : a + 7] = [x, y, 0.0, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]

    def cup_pose(self, k: int) -> np.ndarray:
        """(7,) base centre xyz [m] + wxyz of cup `k` (0 left, 1 right)."""
        d = self.world.data
        return np.concatenate([d.xpos[self._cup_body[k]], d.xquat[self._cup_body[k]]])

    def _object_state(self) -> np.ndarray:
        return np.concatenate([self.cup_pose(0), self.cup_pose(1)])

    def _upright(self, k: int) -> bool:
        return bool(self.world.data.xmat[self._cup_body[k]][8] > UPRIGHT_COS)  # the cup axis' z component

    def upper_cup(self) -> int | None:
        """Index of the cup nested inside the other (0 left, 1 right), or None when they are not nested."""
        p = [self.world.data.xpos[b] for b in self._cup_body]
        if not (self._upright(0) and self._upright(1)) or np.linalg.norm(p[0][:2] - p[1][:2]) >= NEST_XY_TOL_M:
            return None
        dz = float(p[0][2] - p[1][2])
        for upper, d in ((0, dz), (1, -dz)):
            if NEST_DZ_M[0] <= d <= NEST_DZ_M[1]:
                return upper
        return None

    def _monitor(self) -> None:
        upper = self.upper_cup()
        if self._mode is None and upper is not None:
            self._mode = self.modes[upper]
        self._track_stages(upper)

    def _track_stages(self, upper: int | None) -> None:
        """Mark the stages (module docstring) reached after this step."""
        d = self.world.data
        z = [float(d.xpos[b][2]) for b in self._cup_body]
        for k in range(2):
            self._lifted[k] = self._lifted[k] or z[k] > LIFTED_Z_M
        if not all(self._lifted):
            return
        self._reach("both cups lifted")
        for low in range(2):
            high = 1 - low
            if z[low] < ON_TABLE_Z_M and self._upright(low) and z[high] > LIFTED_Z_M:
                self._reach("bottom cup set down")
                dxy = float(np.linalg.norm(d.xpos[self._cup_body[high]][:2] - d.xpos[self._cup_body[low]][:2]))
                if dxy < NEST_XY_TOL_M and z[high] - z[low] < OVER_DZ_M:
                    self._reach("top cup over the bottom one")
        if upper is not None:
            self._reach("nested")

    def success(self) -> bool:
        upper = self.upper_cup()
        if upper is None or self.world.data.xpos[self._cup_body[1 - upper]][2] > ON_TABLE_Z_M:
            return False
        return not self.world.in_contact(self._finger_geoms, self._cup_geoms)

    def expert(self, rng: np.random.Generator) -> WaypointExpert:
        """The scripted expert (module docstring), with the variation a policy needs to learn from: the
        meeting point and, on its own, the top arm's wait are drawn within ``MEET_JITTER_M`` of ``MEET_XY_M``, and each
        grasp lands within ``GRASP_JITTER_M`` of its cup's centre; when the top arm leaves its wait it looks (a
        :class:`~dfmp.sim.expert.Replan` on the observed state) where the bottom cup stands and where
        its own cup hangs in the hand, and lowers it over the bottom cup."""
        top = int(rng.integers(2))
        meet = np.asarray(MEET_XY_M) + rng.uniform(-MEET_JITTER_M, MEET_JITTER_M, 2)
        grasp = [self.cup_pose(k)[:2] + rng.uniform(-GRASP_JITTER_M, GRASP_JITTER_M, 2) for k in range(2)]
        wait = np.asarray(MEET_XY_M) + rng.uniform(-MEET_JITTER_M, MEET_JITTER_M, 2)  # independent of `meet`
        homes = [tuple(self.tcp_xyz(k)) for k in range(2)]
        paths, t_look = self._paths(top, meet, wait, grasp, homes, meet)
        n = self.robot.n_joints + self.n_arms  # the object state's offset in obs["state"]

        def look(obs: dict[str, np.ndarray]) -> list[WaypointPath] | None:
            state = obs.get("state")
            if state is None or len(state) < self.obs_dim:
                return None
            cups = [np.asarray(state[n + 7 * k : n + 7 * k + 2], dtype=np.float64) for k in range(2)]
            hand = np.asarray(paths[top].reference(t_look)[0][:2])  # where the top arm's TCP is told to be
            insert = cups[1 - top] - (cups[top] - hand)  # the top cup's base over the bottom cup's
            return self._paths(top, meet, wait, grasp, homes, insert)[0]

        return WaypointExpert.from_paths(self.ik, self.world.q(), paths, self.modes[top], replan=Replan(t_look, look))

    def _paths(self, top: int, meet: np.ndarray, wait: np.ndarray, grasp: list[np.ndarray],
               homes: list[tuple[float, ...]], insert_xy: np.ndarray) -> tuple[list[WaypointPath], float]:
        """Both arms' paths, and the time [s] the top arm leaves its wait (from then on it heads for ``insert_xy``).
        The bottom arm sets its cup down at ``meet``; the top arm waits beside ``wait`` (both xy [m])."""
        bottom = 1 - top
        grasp_z = CUP_HEIGHT_M - GRASP_DEPTH_M
        mx, my = (float(v) for v in meet)
        wx, wy = (float(v) for v in wait)
        ix, iy = (float(v) for v in insert_xy)
        paths: list[WaypointPath] = []
        t_look = 0.0
        for k in range(2):
            yaw = self.home_yaws[k]
            x, y = (float(v) for v in grasp[k])
            home = homes[k]
            side = 1.0 if k == 0 else -1.0
            points = [
                Waypoint((x, y, HOVER_Z_M), yaw, 0.0, 1.5),
                Waypoint((x, y, grasp_z), yaw, 0.0, 1.0),
                Waypoint((x, y, grasp_z), yaw, 1.0, 0.5),
                Waypoint((x, y, grasp_z), yaw, 1.0, 0.3),
                Waypoint((x, y, CARRY_Z_M), yaw, 1.0, 0.8),
            ]
            if k == bottom:  # set the cup down on the meeting point, let go, back away
                points += [
                    Waypoint((mx, my, CARRY_Z_M), yaw, 1.0, 1.2),
                    Waypoint((mx, my, grasp_z + 0.004), yaw, 1.0, 0.8),
                    Waypoint((mx, my, grasp_z + 0.004), yaw, 0.0, 0.4),
                    Waypoint((mx, my, grasp_z + 0.004), yaw, 0.0, 0.2),
                    Waypoint((mx, my, HOVER_Z_M), yaw, 0.0, 0.4),
                    Waypoint((home[0], home[1], 0.3), yaw, 0.0, 0.8),
                ]
            else:  # wait beside the meeting point, then lower the cup into the other one and let go
                insert_z = 2 * CUP_HEIGHT_M - INSERT_DEPTH_M - GRASP_DEPTH_M
                wait_y, wait_dz = WAIT_OFFSET_M[self.robot.arms[k].name]
                points += [
                    Waypoint((wx, wy + side * wait_y, CARRY_Z_M + wait_dz), yaw, 1.0, 1.2),
                    Waypoint((wx, wy + side * wait_y, CARRY_Z_M + wait_dz), yaw, 1.0, 2.6),  # until the other hand is gone
                ]
                t_look = sum(w.duration_s for w in points)
                points += [
                    Waypoint((ix, iy, CARRY_Z_M), yaw, 1.0, 1.1),
                    Waypoint((ix, iy, insert_z), yaw, 1.0, 0.8),
                    Waypoint((ix, iy, insert_z), yaw, 0.0, 0.4),
                    Waypoint((ix, iy, insert_z), yaw, 0.0, 0.3),
                    Waypoint((ix, iy, CARRY_Z_M), yaw, 0.0, 0.6),
                ]
            paths.append(WaypointPath(Waypoint(home, yaw, 0.0, 1.0), points))
        return paths, t_look
