"""Scene builder: floor, table, lights, offscreen cameras and the robot's arms, as one ``MjSpec``.

Frames: the world frame is the robot frame. The table top is the plane z = 0 [m]; each arm's base
stands on it at ``ArmSpec.mount_xyz``, facing +x. Tasks add their objects to the returned spec
(:func:`add_box`) before compiling. Cameras (all offscreen, see :data:`CAMERAS`):

- ``front``: 0.6 m in front of and 0.95 m above the workspace, looking down and back at the robot;
- ``side``: to the robot's right, looking at the workspace;
- ``wrist``: on the first arm's TCP body, looking along the approach direction.

Collision classes follow :mod:`dfmp.robots.mjcf`: world geoms are contype 1 / conaffinity 3.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from dfmp.robots.kinematics import mat_to_quat_wxyz
from dfmp.robots.mjcf import WORLD_CONAFFINITY, WORLD_CONTYPE, arm_spec
from dfmp.robots.spec import RobotSpec
from dfmp.sim.errors import SimError

PHYSICS_HZ = 500.0
TABLE_HALF_SIZE_M = (0.65, 0.7, 0.025)
TABLE_CENTER_XY_M = (0.35, 0.0)
WORKSPACE_CENTER_M = (0.45, 0.0, 0.05)
CAMERAS: tuple[str, ...] = ("front", "side", "wrist")


def look_at_quat(pos: Sequence[float], target: Sequence[float], up: Sequence[float] = (0, 0, 1)) -> np.ndarray:
    """Quaternion wxyz of a MuJoCo camera at `pos` looking at `target` (camera looks along its -z)."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return mat_to_quat_wxyz(np.stack([x, y, -f], axis=1))


def add_box(
    body: mujoco.MjsBody,
    name: str,
    half_size: Sequence[float],
    pos: Sequence[float],
    rgba: Sequence[float],
    *,
    mass: float | None = None,
    friction: Sequence[float] = (1.0, 0.005, 0.0001),
    condim: int = 3,
) -> mujoco.MjsGeom:
    """Add a world-class box geom (contype 1 / conaffinity 3) to `body`; half sizes and pos in [m]."""
    g = body.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half_size), pos=list(pos), rgba=list(rgba),
        contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY, friction=list(friction), condim=condim,
    )
    if mass is not None:
        g.mass = mass
    return g


def _single_unprefixed(robot: RobotSpec) -> bool:
    return robot.n_arms == 1 and robot.arms[0].prefix == ""


def _robot_base_spec(robot: RobotSpec) -> mujoco.MjSpec:
    """A single unprefixed arm's own spec (its base moved to the mount); else an empty spec to attach arms to."""
    if not _single_unprefixed(robot):
        return mujoco.MjSpec()
    arm = robot.arms[0]
    spec = arm_spec(arm)
    c, s = np.cos(arm.mount_yaw_rad / 2), np.sin(arm.mount_yaw_rad / 2)
    for b in spec.worldbody.bodies:
        b.pos = list(np.asarray(b.pos) + arm.mount_xyz)
        b.quat = [c, 0, 0, s]
    return spec


def build_scene(robot: RobotSpec, cameras: Sequence[str] = ()) -> mujoco.MjSpec:
    """``MjSpec`` with floor, table, lights, the requested cameras and every arm of `robot`."""
    unknown = [c for c in cameras if c not in CAMERAS]
    if unknown:
        raise SimError(f"unknown cameras {unknown}; available: {', '.join(CAMERAS)}")
    spec = _robot_base_spec(robot)
    spec.modelname = f"dfmp_{robot.name}"
    spec.option.timestep = 1.0 / PHYSICS_HZ
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    wb = spec.worldbody
    tx, ty, tz = TABLE_HALF_SIZE_M
    wb.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], pos=[0, 0, -0.75], rgba=[0.3, 0.32, 0.35, 1],
        contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY,
    )
    add_box(wb, "table", (tx, ty, tz), (TABLE_CENTER_XY_M[0], TABLE_CENTER_XY_M[1], -tz), (0.55, 0.42, 0.3, 1))
    wb.add_light(name="key", pos=[0.6, -0.6, 1.8], dir=[-0.2, 0.3, -1.0], diffuse=[0.7, 0.7, 0.7], castshadow=False)
    wb.add_light(name="fill", pos=[-0.5, 0.8, 1.5], dir=[0.5, -0.4, -1.0], diffuse=[0.3, 0.3, 0.3], castshadow=False)
    if not _single_unprefixed(robot):
        for arm in robot.arms:
            c, s = np.cos(arm.mount_yaw_rad / 2), np.sin(arm.mount_yaw_rad / 2)
            frame = wb.add_frame(pos=list(arm.mount_xyz), quat=[c, 0, 0, s])
            spec.attach(arm_spec(arm), prefix=arm.prefix, frame=frame)
    cx, cy, cz = WORKSPACE_CENTER_M
    if "front" in cameras:
        # Close and high enough that a 4 cm block is ~4 px at 64x64 (from 1.35 m away it was ~2 px, and the
        # small CPU encoder took 500 steps instead of 100 to start localising it from reset frames).
        pos = (cx + 0.6, cy, 0.95)
        wb.add_camera(name="front", pos=list(pos), quat=list(look_at_quat(pos, (cx - 0.05, cy + 0.02, 0.0))), fovy=45)
    if "side" in cameras:
        pos = (cx - 0.05, cy - 1.2, 0.75)
        wb.add_camera(name="side", pos=list(pos), quat=list(look_at_quat(pos, (cx - 0.1, cy, cz + 0.1))), fovy=55)
    if "wrist" in cameras:
        arm = robot.arms[0]
        tcp = spec.body(arm.prefix + arm.ee_frame)
        # Behind and beside the fingers, looking along the TCP's +z (the approach direction).
        tcp.add_camera(name="wrist", pos=[0.07, 0.0, -0.12], quat=list(look_at_quat((0.07, 0, -0.12), (0, 0, 0.3), (-1, 0, 0))), fovy=70)
    return spec
