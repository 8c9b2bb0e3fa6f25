"""Inverse kinematics with mink: TCP frame task + posture task, configuration and velocity limits.

One small API::

    ik = IKSolver(get_robot_spec("ur5"))
    q_target = ik.solve(q_now, target_pose)       # q_now (n_total,) [rad]; target (n_arms, 7) or (7,)
    res = ik.solve_full(q_now, target_pose)       # IKResult: q, converged, pos_err_m, rot_err_rad, iterations

Targets are TCP poses in the robot frame, xyz [m] + quaternion wxyz (or homogeneous transforms
(n_arms, 4, 4) / (4, 4)). Each iteration solves mink's
QP (solver ``daqp``) for a joint velocity over ``dt_s`` under the configuration limits (the spec's
q_min/q_max) and velocity limits (the spec's v_max), and integrates it; the loop stops when the
position and orientation errors are below the tolerances or after ``max_iters``. The result is always
inside [q_min, q_max] (clipped as a last guard). An unreachable target returns the closest
configuration found with ``converged=False``; NaN/Inf in ``q_now`` or the target raises
:class:`~dfmp.robots.errors.IKError`. Arms are solved independently (each has its own mink model).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dfmp.robots.errors import IKError
from dfmp.robots.kinematics import matrix_to_pose, mount_transform, pose_to_matrix
from dfmp.robots.spec import ArmSpec, RobotSpec

SOLVER = "daqp"


@dataclass(frozen=True)
class IKConfig:
    """IK settings.

    Attributes:
        dt_s: integration step of one iteration [s]; with the velocity limit, a joint moves at most
            v_max * dt_s [rad] per iteration.
        max_iters: iteration cap per solve.
        pos_tol_m: position tolerance [m].
        rot_tol_rad: orientation tolerance [rad].
        position_cost, orientation_cost: frame task weights ([1/m], [1/rad]).
        posture_cost: posture task weight [1/rad] (pulls redundant joints toward q_home).
        damping: Levenberg-Marquardt damping of the QP.
    """

    dt_s: float = 0.05
    max_iters: int = 60
    pos_tol_m: float = 1e-4
    rot_tol_rad: float = 1e-3
    position_cost: float = 1.0
    orientation_cost: float = 1.0
    posture_cost: float = 1e-3
    damping: float = 1e-4

    def __post_init__(self) -> None:
        if not self.dt_s > 0:
            raise IKError(f"dt_s must be > 0 [s], got {self.dt_s}")
        if self.max_iters < 1:
            raise IKError(f"max_iters must be >= 1, got {self.max_iters}")
        if not (self.pos_tol_m > 0 and self.rot_tol_rad > 0):
            raise IKError(f"tolerances must be > 0, got {self.pos_tol_m} m / {self.rot_tol_rad} rad")


@dataclass(frozen=True)
class IKResult:
    """Outcome of one solve.

    Attributes:
        q: (n_total,) joint configuration [rad], inside the limits.
        converged: every arm met both tolerances.
        pos_err_m: (n_arms,) remaining position error [m].
        rot_err_rad: (n_arms,) remaining orientation error [rad].
        iterations: (n_arms,) iterations used.
    """

    q: np.ndarray
    converged: bool
    pos_err_m: np.ndarray
    rot_err_rad: np.ndarray
    iterations: np.ndarray


class _ArmIK:
    """mink problem of one arm (its own kinematic MuJoCo model, base at the origin)."""

    def __init__(self, arm: ArmSpec, cfg: IKConfig) -> None:
        import mink

        from dfmp.robots.mjcf import arm_spec

        self.mink = mink
        self.arm = arm
        self.cfg = cfg
        self.model = arm_spec(arm, gripper=False, actuators=False).compile()
        if self.model.nq != arm.n_joints:
            raise IKError(f"IK model of {arm.name} has nq={self.model.nq}, expected {arm.n_joints}")
        self.configuration = mink.Configuration(self.model)
        self.frame_task = mink.FrameTask(
            arm.ee_frame, "site", position_cost=cfg.position_cost, orientation_cost=cfg.orientation_cost, lm_damping=1e-3
        )
        self.posture_task = mink.PostureTask(self.model, cost=cfg.posture_cost)
        self.posture_task.set_target(arm.q_home)
        self.limits = [
            mink.ConfigurationLimit(self.model),
            mink.VelocityLimit(self.model, {n: float(v) for n, v in zip(arm.joint_names, arm.v_max, strict=True)}),
        ]
        self.base_from_robot = np.linalg.inv(mount_transform(arm))
        self._site = self.model.site(arm.ee_frame).id

    def _errors(self, T_target: np.ndarray) -> tuple[float, float]:
        d = self.configuration.data
        p = d.site_xpos[self._site]
        R = d.site_xmat[self._site].reshape(3, 3)
        dR = T_target[:3, :3] @ R.T
        c = np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)
        return float(np.linalg.norm(T_target[:3, 3] - p)), float(np.arccos(c))

    def solve(self, q_now: np.ndarray, T_robot_target: np.ndarray) -> tuple[np.ndarray, float, float, int]:
        mink, cfg = self.mink, self.cfg
        T = self.base_from_robot @ T_robot_target
        q0 = np.clip(q_now, self.arm.q_min, self.arm.q_max)
        self.configuration.update(q0)
        self.frame_task.set_target(mink.SE3.from_matrix(T))
        tasks = [self.frame_task, self.posture_task]
        best_q, best = q0.copy(), self._errors(T)
        it = 0
        for it in range(1, cfg.max_iters + 1):
            if best[0] < cfg.pos_tol_m and best[1] < cfg.rot_tol_rad:
                it -= 1
                break
            v = mink.solve_ik(self.configuration, tasks, cfg.dt_s, SOLVER, damping=cfg.damping, limits=self.limits)
            self.configuration.integrate_inplace(v, cfg.dt_s)
            err = self._errors(T)
            if err[0] + 0.1 * err[1] < best[0] + 0.1 * best[1]:
                best_q, best = self.configuration.q.copy(), err
            elif np.max(np.abs(v)) * cfg.dt_s < 1e-7:
                break  # stalled: unreachable or at a limit
        return np.clip(best_q, self.arm.q_min, self.arm.q_max), best[0], best[1], it


class IKSolver:
    """``solve(q_now, target_pose) -> q_target`` for every arm of a robot (see the module docstring)."""

    def __init__(self, spec: RobotSpec, config: IKConfig | None = None) -> None:
        self.spec = spec
        self.config = config or IKConfig()
        self._arms = [_ArmIK(a, self.config) for a in spec.arms]
        self._slices = spec.joint_slices()

    def _targets(self, target_pose: np.ndarray) -> np.ndarray:
        t = np.asarray(target_pose, dtype=np.float64)
        if t.shape[-2:] == (4, 4):  # homogeneous transforms (4, 4) or (n_arms, 4, 4)
            if not np.all(np.isfinite(t)):
                raise IKError(f"target_pose must be finite, got {t.tolist()}")
            t = np.stack([matrix_to_pose(T) for T in t.reshape(-1, 4, 4)])
        if t.shape == (7,) and self.spec.n_arms == 1:
            t = t[None]
        if t.shape != (self.spec.n_arms, 7):
            raise IKError(f"target_pose has shape {t.shape}, expected ({self.spec.n_arms}, 7) xyz + wxyz")
        if not np.all(np.isfinite(t)):
            raise IKError(f"target_pose must be finite, got {t.tolist()}")
        if np.any(np.linalg.norm(t[:, 3:], axis=1) < 1e-9):
            raise IKError(f"target_pose quaternion must be non-zero, got {t[:, 3:].tolist()}")
        return t

    def solve_full(self, q_now: np.ndarray, target_pose: np.ndarray) -> IKResult:
        """Solve for every arm; returns an :class:`IKResult` (q always inside the limits)."""
        q_now = np.asarray(q_now, dtype=np.float64)
        if q_now.shape != (self.spec.n_joints,):
            raise IKError(f"q_now has shape {q_now.shape}, expected ({self.spec.n_joints},)")
        if not np.all(np.isfinite(q_now)):
            raise IKError(f"q_now must be finite, got {q_now.tolist()}")
        targets = self._targets(target_pose)
        q = np.empty(self.spec.n_joints)
        n = self.spec.n_arms
        pe, re, its = np.empty(n), np.empty(n), np.empty(n, dtype=int)
        for k, (arm_ik, sl) in enumerate(zip(self._arms, self._slices, strict=True)):
            q[sl], pe[k], re[k], its[k] = arm_ik.solve(q_now[sl], pose_to_matrix(targets[k]))
        conv = bool(np.all(pe < self.config.pos_tol_m) and np.all(re < self.config.rot_tol_rad))
        return IKResult(q=q, converged=conv, pos_err_m=pe, rot_err_rad=re, iterations=its)

    def solve(self, q_now: np.ndarray, target_pose: np.ndarray) -> np.ndarray:
        """Joint target (n_total,) [rad] reaching ``target_pose`` (n_arms, 7) as closely as the limits allow."""
        return self.solve_full(q_now, target_pose).q
