"""A robot of your own in one file: the UFACTORY xArm7, from the URDF example-robot-data ships.

    python examples/04_custom_robot.py [--episodes 2]

Everything dfmp needs to know about a robot is its spec (joint names and limits, home pose, TCP,
gripper, driver rate) with an :class:`ArmDescription` (which URDF, where the TCP and the gripper go)
and one ``@register_robot``. Saved as ``dfmp/robots/models/xarm7.py`` (or as a module listed in the
``dfmp.robots`` entry-point group of your own distribution) it is what ``dfmp sim expert --robot xarm7``,
``dfmp collect --robot xarm7`` and ``dfmp doctor`` see; here it is registered in this process. Its
pin kinematics and MuJoCo model are built from the same URDF; the scripted expert picks and places
with it; the hardware-free ``kinematic`` driver runs it behind the safety layer. (A real xArm would
add a ``Driver`` subclass registered as ``@register_driver("xarm7")``, its SDK imported in ``connect()``.)
"""

from __future__ import annotations

import argparse

import numpy as np

from dfmp.robots.spec import ArmDescription, ArmSpec, GripperSpec, RobotSpec, get_robot_spec, register_robot

DESCRIPTION = ArmDescription(
    urdf="xarm_description/urdf/xarm7.urdf",  # no gripper in the URDF: the TCP sits 0.15 m past the flange
    tcp_parent="link_eef", tcp_offset_m=(0.0, 0.0, 0.15), mount_body="link_eef",
)


def xarm7_arm() -> ArmSpec:
    return ArmSpec(
        name="xarm7",
        joint_names=tuple(f"joint{i}" for i in range(1, 8)),
        # joint ranges and the 180 deg/s joint speed as in xarm_description's URDF (UFACTORY xArm7)
        q_min=np.array([-2 * np.pi, -2.059, -2 * np.pi, -0.19198, -2 * np.pi, -1.69297, -2 * np.pi]),
        q_max=np.array([2 * np.pi, 2.0944, 2 * np.pi, 3.927, 2 * np.pi, np.pi, 2 * np.pi]),
        v_max=np.full(7, np.pi),
        a_max=np.full(7, 8.0),  # teleop-safe acceleration [rad/s^2] and jerk [rad/s^3], as for the UR5
        j_max=np.full(7, 80.0),
        q_home=np.array([0.0, -0.4, 0.0, 0.9, 0.0, 1.3, 0.0]),  # TCP 0.36 m ahead, 0.29 m up, pointing down
        ee_frame="tcp",
        gripper=GripperSpec(open_m=0.085, closed_m=0.0, max_speed=0.15),
        driver_hz=250.0,
        description=DESCRIPTION,
    )


@register_robot("xarm7")
def xarm7() -> RobotSpec:
    return RobotSpec("xarm7", (xarm7_arm(),))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=2, help="scripted pick-and-place episodes in the sim")
    args = ap.parse_args()

    from dfmp.clock import SimClock
    from dfmp.robots.driver import SafeDriver, make_driver
    from dfmp.robots.kinematics import Kinematics
    from dfmp.sim.rollout import rollout
    from dfmp.sim.tasks import make_task

    spec = get_robot_spec("xarm7")
    tcp = Kinematics(spec).fk(spec.q_home)[0]
    print(f"{spec.name}: {spec.n_joints} joints, action dim {spec.action_dim_joint}, home TCP at {np.round(tcp[:3], 3)} m")

    task = make_task("pick_place", robot="xarm7")
    for seed in range(args.episodes):
        r = rollout(task, task.expert, seed=seed)
        print(f"expert episode {seed}: success {r.success}, grasp {r.mode}, {r.steps} steps")
    task.close()

    clock = SimClock(0)
    with SafeDriver(make_driver("kinematic", robot="xarm7", clock=clock), clock=clock) as robot:
        robot.command(spec.q_home + 0.2, np.array([1.0]))
        for _ in range(250):  # one second at the driver rate
            clock.advance_ns(4_000_000)
            robot.step()
        print(f"kinematic dry run: moved to {np.round(robot.read_state().position, 3)} rad (safety layer and interpolator in front)")


if __name__ == "__main__":
    main()
