"""Forward kinematics and Jacobians of a :class:`~dfmp.robots.spec.RobotSpec` with pin, per arm.

Poses are in the robot frame (each arm's base placed by ``ArmSpec.mount_xyz`` / ``mount_yaw_rad``),
written as xyz [m] + quaternion wxyz, one row per arm::

    kin = Kinematics(get_robot_spec("panda"))
    pose = kin.fk(q)            # q (n_total,) [rad]  ->  (n_arms, 7)
    J = kin.jacobian(q)         # (n_arms, 6, n_total): rows vx vy vz wx wy wz of each TCP,
                                # world-aligned at the TCP origin ([m/s], [rad/s] per [rad/s])
    ee = kin.ee_actions(a)      # joint actions (N, n_total + n_arms) -> EE actions (N, 8 n_arms)

End-effector actions (the EE action space of datasets, policies and the deploy controller) are per arm
``[x, y, z [m], qw, qx, qy, qz, gripper [0, 1]]`` (:data:`EE_DIM_PER_ARM` = 8), arms concatenated in the
spec's order. A quaternion and its negative are one rotation; a policy learns each of its components,
so every quaternion is put on the side of its arm's TCP orientation at ``q_home`` (a top-down hand has
w ≈ 0, where ``w >= 0`` would flip the sign back and forth).
"""

from __future__ import annotations

import numpy as np

from dfmp.messages import EE_DIM_PER_ARM
from dfmp.robots.description import load_pin_model
from dfmp.robots.errors import KinematicsError
from dfmp.robots.spec import ArmSpec, RobotSpec


def mount_transform(arm: ArmSpec) -> np.ndarray:
    """(4, 4) homogeneous transform robot-frame <- arm-base frame."""
    c, s = np.cos(arm.mount_yaw_rad), np.sin(arm.mount_yaw_rad)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = arm.mount_xyz
    return T


def mat_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) unit quaternion wxyz with w >= 0."""
    import mujoco

    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q if q[0] >= 0 else -q


def quat_wxyz_to_mat(q: np.ndarray) -> np.ndarray:
    """(4,) quaternion wxyz (normalised here) -> (3, 3) rotation matrix."""
    import mujoco

    q = np.asarray(q, dtype=np.float64)
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, q / np.linalg.norm(q))
    return R.reshape(3, 3)


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """(7,) xyz + wxyz -> (4, 4) homogeneous transform."""
    pose = np.asarray(pose, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = quat_wxyz_to_mat(pose[3:7])
    T[:3, 3] = pose[:3]
    return T


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous transform -> (7,) xyz + wxyz."""
    return np.concatenate([T[:3, 3], mat_to_quat_wxyz(T[:3, :3])])


class Kinematics:
    """pin forward kinematics and TCP Jacobians for every arm of a robot."""

    def __init__(self, spec: RobotSpec) -> None:
        import pinocchio as pin

        self._pin = pin
        self.spec = spec
        self._models = [load_pin_model(a) for a in spec.arms]
        self._datas = [m.createData() for m in self._models]
        self._frames = [m.getFrameId(a.ee_frame) for m, a in zip(self._models, spec.arms, strict=True)]
        self._mounts = [mount_transform(a) for a in spec.arms]
        self._slices = spec.joint_slices()

    def _check(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.spec.n_joints,):
            raise KinematicsError(f"q has shape {q.shape}, expected ({self.spec.n_joints},) for {self.spec.name}")
        if not np.all(np.isfinite(q)):
            raise KinematicsError(f"q must be finite, got {q}")
        return q

    def fk_matrices(self, q: np.ndarray) -> np.ndarray:
        """TCP transforms robot-frame <- TCP, (n_arms, 4, 4), for q (n_total,) [rad]."""
        q = self._check(q)
        out = np.empty((self.spec.n_arms, 4, 4))
        for k, (m, d, f, M, sl) in enumerate(zip(self._models, self._datas, self._frames, self._mounts, self._slices, strict=True)):
            self._pin.framesForwardKinematics(m, d, q[sl])
            out[k] = M @ d.oMf[f].homogeneous
        return out

    def fk(self, q: np.ndarray) -> np.ndarray:
        """TCP poses (n_arms, 7) xyz [m] + quaternion wxyz in the robot frame, for q (n_total,) [rad]."""
        return np.stack([matrix_to_pose(T) for T in self.fk_matrices(q)])

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """TCP Jacobians (n_arms, 6, n_total), world-aligned at the TCP origin: [v; w] = J @ dq."""
        q = self._check(q)
        pin = self._pin
        out = np.zeros((self.spec.n_arms, 6, self.spec.n_joints))
        for k, (m, d, f, M, sl) in enumerate(zip(self._models, self._datas, self._frames, self._mounts, self._slices, strict=True)):
            J = pin.computeFrameJacobian(m, d, q[sl], f, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            R = M[:3, :3]
            out[k, :3, sl] = R @ J[:3]
            out[k, 3:, sl] = R @ J[3:]
        return out

    def ee_actions(self, joint_actions: np.ndarray) -> np.ndarray:
        """Joint actions (N, n_total + n_arms) in :meth:`RobotSpec.join_action`'s layout (per arm: joint
        targets [rad], gripper) -> end-effector actions (N, 8 n_arms): the TCP pose each joint target
        reaches, with the arm's gripper command (module docstring; quaternions on the q_home side)."""
        a = np.asarray(joint_actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != self.spec.action_dim_joint:
            raise KinematicsError(f"joint actions must be (N, {self.spec.action_dim_joint}) for {self.spec.name}, got {a.shape}")
        ref = self.fk(self.spec.q_home)[:, 3:]  # (n_arms, 4)
        out = np.empty((a.shape[0], EE_DIM_PER_ARM * self.spec.n_arms))
        for i, row in enumerate(a):
            q, g = self.spec.split_action(row)
            pose = self.fk(q)
            flip = np.sum(pose[:, 3:] * ref, axis=1) < 0
            pose[flip, 3:] *= -1.0
            out[i] = np.concatenate([pose, np.asarray(g, dtype=np.float64).reshape(-1, 1)], axis=1).reshape(-1)
        return out
