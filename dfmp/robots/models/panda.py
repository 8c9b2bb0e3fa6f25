"""Franka Emika Panda with the Franka Hand (single and bimanual): spec, URDF, Gello defaults."""

from __future__ import annotations

import numpy as np

from dfmp.robots.spec import ArmDescription, ArmSpec, GripperSpec, RobotSpec, register_robot

# The URDF has the hand and its TCP; its mesh fingers are replaced by box fingers in MuJoCo.
DESCRIPTION = ArmDescription(urdf="panda_description/urdf/panda.urdf", remove_bodies=("panda_leftfinger", "panda_rightfinger"))

# Gello leader (Dynamixel ids, signs, calibration pose [rad]); offsets stay zero until `dfmp calibrate gello`.
GELLO = {
    "ids": [1, 2, 3, 4, 5, 6, 7],
    "signs": [1, -1, 1, 1, 1, -1, 1],
    "offsets_rad": [0.0] * 7,
    "calibration_pose_rad": [0.0, 0.0, 0.0, -1.5708, 0.0, 1.5708, 0.0],
    "gripper": {"id": 8, "open_ticks": 2048, "closed_ticks": 2560},
    "baud": 57600,
    "notes": {"status": "uncalibrated: run `dfmp calibrate gello --robot panda --port PORT`"},
}


def panda_arm(prefix: str = "", mount_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0), mount_yaw_rad: float = 0.0) -> ArmSpec:
    """One Panda arm; ``prefix``/``mount_*`` place it inside a multi-arm robot."""
    return ArmSpec(
        name="panda",
        joint_names=tuple(f"panda_joint{i}" for i in range(1, 8)),
        # Franka Control Interface documentation, "Robot and interface specifications"
        # (frankaemika.github.io/docs/control_parameters.html), joint space limits:
        q_min=np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]),
        q_max=np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]),
        v_max=np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100]),
        a_max=np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]),
        j_max=np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]),
        q_home=np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4]),
        ee_frame="panda_hand_tcp",
        # Franka Hand datasheet: stroke 80 mm (40 mm per finger), speed 50 mm/s per finger.
        gripper=GripperSpec(open_m=0.08, closed_m=0.0, max_speed=0.1),
        # libfranka real-time control loop: 1 kHz.
        driver_hz=1000.0,
        description=DESCRIPTION,
        mount_xyz=np.array(mount_xyz, dtype=float),
        mount_yaw_rad=mount_yaw_rad,
        prefix=prefix,
    )


@register_robot("panda", leaders={"gello": GELLO})
def panda() -> RobotSpec:
    """A single Panda on panda-python (:mod:`dfmp.robots.drivers.franka`)."""
    return RobotSpec("panda", (panda_arm(),))


@register_robot("panda_bimanual")
def panda_bimanual() -> RobotSpec:
    """Two Pandas 0.6 m apart along y, both facing +x (the seed paper's bimanual cup stacking setup); sim only."""
    return RobotSpec(
        "panda_bimanual",
        (panda_arm(prefix="left/", mount_xyz=(0.0, 0.3, 0.0)), panda_arm(prefix="right/", mount_xyz=(0.0, -0.3, 0.0))),
    )
