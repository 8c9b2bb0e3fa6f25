"""Universal Robots UR5 (CB3) with a Robotiq 2F-85-like parallel gripper: spec, URDF, Gello defaults."""

from __future__ import annotations

import numpy as np

from dfmp.robots.spec import ArmDescription, ArmSpec, GripperSpec, RobotSpec, register_robot

# The URDF has no gripper: a 2F-85-like gripper whose fingertip centre is 0.15 m past the flange.
DESCRIPTION = ArmDescription(
    urdf="ur_description/urdf/ur5_robot.urdf", tcp_parent="tool0", tcp_offset_m=(0.0, 0.0, 0.15), mount_body="tool0"
)

# Gello leader (Dynamixel ids, signs, calibration pose [rad]); offsets stay zero until `dfmp calibrate gello`.
GELLO = {
    "ids": [1, 2, 3, 4, 5, 6],
    "signs": [1, 1, -1, 1, 1, 1],
    "offsets_rad": [0.0] * 6,
    "calibration_pose_rad": [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0],
    "gripper": {"id": 7, "open_ticks": 2048, "closed_ticks": 2560},
    "baud": 57600,
    "notes": {"status": "uncalibrated: run `dfmp calibrate gello --robot ur5 --port PORT`"},
}


def ur5_arm(prefix: str = "", mount_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0), mount_yaw_rad: float = 0.0) -> ArmSpec:
    """One UR5 arm; ``prefix``/``mount_*`` place it inside a multi-arm robot."""
    return ArmSpec(
        name="ur5",
        joint_names=(
            "shoulder_pan_joint",
            "shoulder_lift_joint",
            "elbow_joint",
            "wrist_1_joint",
            "wrist_2_joint",
            "wrist_3_joint",
        ),
        # UR5 technical specifications (CB3, universal-robots.com "UR5 Technical specifications"):
        # working range +-360 deg on all joints. The elbow is kept to +-180 deg as in ur_description's
        # joint-limited URDF (beyond that the forearm hits the upper arm).
        q_min=np.array([-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi]),
        q_max=np.array([2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi]),
        # Same datasheet: joint speed 180 deg/s on all joints.
        v_max=np.full(6, np.pi),
        # The datasheet gives no joint acceleration; the URScript manual (movej/servoj) caps joint
        # acceleration at 40 rad/s^2 in the controller; we use a teleop-safe 8 rad/s^2 and 80 rad/s^3.
        a_max=np.full(6, 8.0),
        j_max=np.full(6, 80.0),
        q_home=np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0]),
        ee_frame="tcp",
        # Robotiq 2F-85 datasheet: stroke 85 mm, closing speed 20-150 mm/s.
        gripper=GripperSpec(open_m=0.085, closed_m=0.0, max_speed=0.15),
        # ur-rtde servoJ streams at 500 Hz (CB3 controller cycle 125 Hz, e-Series 500 Hz).
        driver_hz=500.0,
        description=DESCRIPTION,
        mount_xyz=np.array(mount_xyz, dtype=float),
        mount_yaw_rad=mount_yaw_rad,
        prefix=prefix,
    )


@register_robot("ur5", leaders={"gello": GELLO})
def ur5() -> RobotSpec:
    """A single UR5 on ur-rtde (:mod:`dfmp.robots.drivers.ur5`)."""
    return RobotSpec("ur5", (ur5_arm(),))


@register_robot("ur5_bimanual")
def ur5_bimanual() -> RobotSpec:
    """Two UR5s 0.6 m apart along y, both facing +x (the bimanual cup stacking setup on UR5s); sim only."""
    return RobotSpec(
        "ur5_bimanual",
        (ur5_arm(prefix="left/", mount_xyz=(0.0, 0.3, 0.0)), ur5_arm(prefix="right/", mount_xyz=(0.0, -0.3, 0.0))),
    )
