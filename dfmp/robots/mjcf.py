"""MuJoCo model of an arm, compiled from the same URDF as the pin model, via ``mujoco.MjSpec``.

:func:`arm_spec` returns an ``MjSpec`` holding one arm on the world body (arm base at the origin):

- the URDF's STL collision meshes (visual DAE meshes are dropped), static frames kept;
- a site named ``ArmSpec.ee_frame`` at the TCP (z along the approach direction);
- a parallel-jaw gripper on the TCP body: two box fingers on slide joints ``finger_left`` /
  ``finger_right`` (joint value = half the jaw width [m], 0 closed), each with a position actuator;
- one position actuator per arm joint (named like the joint), gains scaled by the URDF's effort
  limit, critically damped, with gravity compensation on the arm's bodies (as real arm controllers do).

Collision classes (``contype`` / ``conaffinity``): the robot's geoms are 2 / 1, so they touch the
world's geoms (1 / 3) but never each other. Names are unprefixed; a scene attaches the spec with
``ArmSpec.prefix``. Actuator order: the arm joints in spec order, then the two fingers.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dfmp.robots.description import urdf_for_mujoco, urdf_path
from dfmp.robots.errors import RobotError
from dfmp.robots.spec import ArmSpec

ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
WORLD_CONTYPE, WORLD_CONAFFINITY = 1, 3

FINGER_JOINTS = ("finger_left", "finger_right")
FINGER_HALF_SIZE_M = (0.011, 0.006, 0.025)  # box half sizes: across, thickness (slide axis), along approach
FINGER_KP = 600.0  # [N/m]: ~20 N grip per finger when commanded 35 mm past a closed object
FINGER_FORCE_N = 40.0
FINGER_FRICTION = (1.5, 0.02, 0.001)  # sliding, torsional, rolling
ARM_KP_PER_NM = 40.0  # position gain [N·m/rad] per [N·m] of URDF effort limit
JOINT_ARMATURE = 0.1  # reflected rotor inertia [kg·m²], steadies the 2 ms step
ROBOT_RGBA = (0.75, 0.77, 0.8, 1.0)
FINGER_RGBA = (0.2, 0.2, 0.22, 1.0)


def _body(spec: mujoco.MjSpec, name: str) -> mujoco.MjsBody:
    b = spec.body(name)
    if b is None:
        raise RobotError(f"body {name!r} not in the MuJoCo model; it has {[x.name for x in spec.bodies]}")
    return b


def arm_spec(arm: ArmSpec, *, gripper: bool = True, actuators: bool = True) -> mujoco.MjSpec:
    """``MjSpec`` of one arm (see the module docstring); compile with ``.compile()``."""
    desc = arm.description
    spec = mujoco.MjSpec.from_string(urdf_for_mujoco(arm))
    spec.modelname = arm.name
    for name in desc.remove_bodies:
        spec.delete(_body(spec, name))
    if desc.tcp_parent is not None:
        tcp = _body(spec, desc.tcp_parent).add_body(name=arm.ee_frame, pos=list(desc.tcp_offset_m))
    else:
        tcp = _body(spec, arm.ee_frame)
    tcp.add_site(name=arm.ee_frame, size=[0.005, 0.005, 0.005], rgba=[1, 0, 0, 0.5], group=4)

    joints = {j.name: j for j in spec.joints}
    for name in arm.joint_names:
        if name not in joints:
            raise RobotError(f"joint {name!r} not in the MuJoCo model of {arm.name}; it has {list(joints)}")
    for g in spec.geoms:
        g.contype, g.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
        g.rgba = list(ROBOT_RGBA)
    for b in spec.bodies:
        if b.name != "world":
            b.gravcomp = 1.0
    for i, name in enumerate(arm.joint_names):
        j = joints[name]
        j.armature = JOINT_ARMATURE
        j.damping = [1.0, 0.0, 0.0]
        j.range = [float(arm.q_min[i]), float(arm.q_max[i])]
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE

    if gripper:
        _add_gripper(spec, arm, tcp, desc.mount_body)
    if actuators:
        urdf_effort = _urdf_efforts(arm)
        for i, name in enumerate(arm.joint_names):
            a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            a.set_to_position(kp=ARM_KP_PER_NM * urdf_effort[i], dampratio=1.0)
            a.ctrlrange = [float(arm.q_min[i]), float(arm.q_max[i])]
            a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            a.forcerange = [-urdf_effort[i], urdf_effort[i]]
            a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        if gripper:
            for name in FINGER_JOINTS:
                a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
                a.set_to_position(kp=FINGER_KP, dampratio=1.0)
                a.ctrlrange = [0.0, arm.gripper.open_m / 2]
                a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
                a.forcerange = [-FINGER_FORCE_N, FINGER_FORCE_N]
                a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    return spec


def _urdf_efforts(arm: ArmSpec) -> np.ndarray:
    import re

    txt = urdf_path(arm).read_text()
    out = []
    for name in arm.joint_names:
        m = re.search(rf'<joint name="{re.escape(name)}".*?<limit[^>]*effort="([0-9.eE+-]+)"', txt, flags=re.S)
        if m is None:
            raise RobotError(f"no effort limit for {name!r} in the URDF of {arm.name}")
        out.append(float(m.group(1)))
    return np.array(out)


def _add_gripper(spec: mujoco.MjSpec, arm: ArmSpec, tcp: mujoco.MjsBody, mount_body: str | None) -> None:
    """Two box fingers sliding along the TCP's y axis; inner faces at y = +-q (q = half jaw width [m])."""
    hx, hy, hz = FINGER_HALF_SIZE_M
    if mount_body is not None:
        # A housing from the flange to just behind the fingers (a 2F-85-like body).
        mount = _body(spec, mount_body)
        depth = float(np.linalg.norm(arm.description.tcp_offset_m)) - 2 * hz + 0.01
        mount.add_geom(
            name="gripper_housing", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.035, depth / 2 - 0.01, 0],
            pos=[0, 0, depth / 2 - 0.01], rgba=list(FINGER_RGBA), contype=ROBOT_CONTYPE, conaffinity=ROBOT_CONAFFINITY,
            mass=0.6,
        )
        mount.add_geom(
            name="gripper_palm", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, arm.gripper.open_m / 2 + 0.012, 0.01],
            pos=[0, 0, depth - 0.01], rgba=list(FINGER_RGBA), contype=ROBOT_CONTYPE, conaffinity=ROBOT_CONAFFINITY,
            mass=0.2,
        )
    q_open = arm.gripper.open_m / 2
    for name, sign in zip(FINGER_JOINTS, (1.0, -1.0), strict=True):
        b = tcp.add_body(name=name, pos=[0, 0, 0])
        b.gravcomp = 1.0
        b.add_joint(
            name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, sign, 0], range=[0.0, q_open],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE, damping=[2.0, 0.0, 0.0], armature=0.01,
        )
        b.add_geom(
            name=f"{name}_pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, hz], pos=[0, sign * hy, -hz + 0.01],
            rgba=list(FINGER_RGBA), contype=ROBOT_CONTYPE, conaffinity=ROBOT_CONAFFINITY, condim=4,
            friction=list(FINGER_FRICTION), mass=0.05,
        )
