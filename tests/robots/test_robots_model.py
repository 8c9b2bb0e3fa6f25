"""Robot specs, pin kinematics and the MuJoCo model built from the same URDF agree."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dfmp.robots.errors import KinematicsError, UnknownRobotError
from dfmp.robots.kinematics import Kinematics, mat_to_quat_wxyz
from dfmp.robots.mjcf import arm_spec
from dfmp.robots.spec import ROBOTS, get_robot_spec


def test_registry_lists_known_names_on_error():
    assert {"ur5", "panda", "panda_bimanual"} <= set(ROBOTS)
    with pytest.raises(UnknownRobotError, match="ur5"):
        get_robot_spec("kuka")


def test_spec_views_concatenate_arms():
    s = get_robot_spec("panda_bimanual")
    assert s.n_joints == 14 and s.n_arms == 2 and s.action_dim_joint == 16
    assert s.q_min.shape == (14,) and len(s.joint_names) == 14
    a = np.arange(16.0)
    q, g = s.split_action(a)
    assert q.shape == (14,) and g.tolist() == [7.0, 15.0]
    np.testing.assert_array_equal(s.join_action(q, g), a)


def _random_q(spec, rng):
    lo, hi = np.maximum(spec.q_min, -np.pi), np.minimum(spec.q_max, np.pi)
    return rng.uniform(lo, hi)


@pytest.mark.parametrize("robot", ["ur5", "panda"])
def test_pin_and_mujoco_tcp_poses_agree(robot):
    spec = get_robot_spec(robot)
    arm = spec.arms[0]
    kin = Kinematics(spec)
    model = arm_spec(arm).compile()
    data = mujoco.MjData(model)
    qadr = [model.joint(n).qposadr[0] for n in arm.joint_names]
    site = model.site(arm.ee_frame).id
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = _random_q(spec, rng)
        data.qpos[qadr] = q
        mujoco.mj_kinematics(model, data)
        pose = kin.fk(q)[0]
        np.testing.assert_allclose(data.site_xpos[site], pose[:3], atol=1e-6)
        quat = mat_to_quat_wxyz(data.site_xmat[site].reshape(3, 3))
        assert min(np.abs(quat - pose[3:]).max(), np.abs(quat + pose[3:]).max()) < 1e-6


@pytest.mark.parametrize("robot", ["ur5", "panda", "panda_bimanual"])
def test_jacobian_matches_finite_differences(robot):
    spec = get_robot_spec(robot)
    kin = Kinematics(spec)
    rng = np.random.default_rng(1)
    q = _random_q(spec, rng)
    J = kin.jacobian(q)
    T0 = kin.fk_matrices(q)
    eps = 1e-6
    for i in range(spec.n_joints):
        dq = np.zeros(spec.n_joints)
        dq[i] = eps
        T1 = kin.fk_matrices(q + dq)
        for k in range(spec.n_arms):
            v = (T1[k, :3, 3] - T0[k, :3, 3]) / eps
            dR = T1[k, :3, :3] @ T0[k, :3, :3].T
            w = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2 * eps)
            np.testing.assert_allclose(J[k, :3, i], v, atol=1e-5)
            np.testing.assert_allclose(J[k, 3:, i], w, atol=1e-5)


def test_ur5_bimanual_is_two_prefixed_ur5s():
    s = get_robot_spec("ur5_bimanual")
    assert s.n_joints == 12 and s.n_arms == 2 and s.action_dim_joint == 14
    assert s.joint_names[0] == "left/shoulder_pan_joint" and s.joint_names[6] == "right/shoulder_pan_joint"
    np.testing.assert_array_equal(s.q_home, np.tile(get_robot_spec("ur5").q_home, 2))


def test_bimanual_arms_are_mounted_apart():
    spec = get_robot_spec("panda_bimanual")
    pose = Kinematics(spec).fk(spec.q_home)
    np.testing.assert_allclose(pose[0, 1] - pose[1, 1], 0.6, atol=1e-9)


def test_kinematics_rejects_bad_q():
    kin = Kinematics(get_robot_spec("ur5"))
    with pytest.raises(KinematicsError, match="shape"):
        kin.fk(np.zeros(7))
    with pytest.raises(KinematicsError, match="finite"):
        kin.fk(np.array([np.nan] + [0.0] * 5))


def test_spec_validation_names_the_bad_value():
    import dataclasses

    from dfmp.robots.errors import RobotError
    from dfmp.robots.models.ur5 import ur5_arm
    from dfmp.robots.spec import GripperSpec

    arm = ur5_arm()
    with pytest.raises(RobotError, match="q_home"):
        dataclasses.replace(arm, q_home=arm.q_max + 1.0)
    with pytest.raises(RobotError, match=r"shape \(5,\)"):
        dataclasses.replace(arm, v_max=np.ones(5))
    with pytest.raises(RobotError, match="closed_m"):
        GripperSpec(open_m=0.01, closed_m=0.02, max_speed=0.1)
    g = arm.gripper
    assert g.width_m(0.0) == g.open_m and g.width_m(1.0) == g.closed_m
    assert g.command(g.width_m(0.3)) == pytest.approx(0.3)


def test_limits_are_inside_the_urdf_limits():
    import pinocchio as pin

    from dfmp.robots.description import urdf_path

    for name in ("ur5", "panda"):
        arm = get_robot_spec(name).arms[0]
        full = pin.buildModelFromUrdf(str(urdf_path(arm)))
        for i, j in enumerate(arm.joint_names):
            jid = full.getJointId(j)
            lo, hi = full.lowerPositionLimit[full.idx_qs[jid]], full.upperPositionLimit[full.idx_qs[jid]]
            assert lo - 1e-9 <= arm.q_min[i] < arm.q_max[i] <= hi + 1e-9, (name, j)
