"""SimWorld: a compiled MuJoCo scene stepped in lock-step at 500 Hz with position actuators.

How a driver (or a test) uses it::

    world = task.world                    # or SimWorld(build_scene(spec).compile(), spec)
    world.reset(q=spec.q_home)            # physics state back to t = 0, targets = q
    world.set_targets(q_rad, gripper)     # (n_total,) [rad], (n_arms,) in [0, 1]; clipped to limits
    world.step()                          # one 2 ms physics step (time_ns += 2_000_000)
    world.step_control(q, g, 17)          # set targets, then 17 physics steps in one call
    state = world.joint_state()           # dfmp.messages.JointState stamped with time_ns
    img = world.render("front")           # (H, W, 3) uint8, needs MUJOCO_GL=egl offscreen

Nothing here sleeps or reads a wall clock: ``time_ns`` is simulated time, so a driver that wants real
time paces ``step()`` itself (e.g. with ``dfmp.rate.RateLoop``). Targets go straight to the position
actuators (critically damped, gravity compensated); smoothing a 30 Hz stream (ruckig) is the
driver's job. The finger setpoints move toward the gripper target no faster than the spec's
``GripperSpec.max_speed`` (per step for :meth:`step`, per call for :meth:`step_control`). Monitors added with :meth:`add_monitor` run after every :meth:`step` call and once
after every :meth:`step_control` call (tasks use them to watch contacts and grasps). The world is
deterministic: the same reset and the same target sequence give the same trajectory.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from dfmp.messages import JointState
from dfmp.robots.kinematics import mat_to_quat_wxyz
from dfmp.robots.mjcf import FINGER_JOINTS, ROBOT_CONTYPE
from dfmp.robots.spec import RobotSpec
from dfmp.sim.errors import SimError


class SimWorld:
    """Lock-step physics of one robot in its scene (see the module docstring)."""

    def __init__(self, model: mujoco.MjModel, robot: RobotSpec) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.robot = robot
        self.dt_s = float(model.opt.timestep)
        self._dt_ns = round(self.dt_s * 1e9)
        self._steps = 0
        names = robot.joint_names

        def jid(name: str) -> int:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if i < 0:
                raise SimError(f"joint {name!r} not in the scene")
            return i

        def aid(name: str) -> int:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
            if i < 0:
                raise SimError(f"actuator {name!r} not in the scene")
            return i

        self._qadr = np.array([model.jnt_qposadr[jid(n)] for n in names])
        self._vadr = np.array([model.jnt_dofadr[jid(n)] for n in names])
        self._act = np.array([aid(n) for n in names])
        fingers = [[a.prefix + f for f in FINGER_JOINTS] for a in robot.arms]
        self._finger_qadr = np.array([[model.jnt_qposadr[jid(n)] for n in pair] for pair in fingers])
        self._finger_act = np.array([[aid(n) for n in pair] for pair in fingers])
        self._ee_sites = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, a.prefix + a.ee_frame) for a in robot.arms]
        )
        self._q_min, self._q_max = robot.q_min, robot.q_max
        self._monitors: list[Callable[[SimWorld], None]] = []
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.q_target = robot.q_home.copy()
        self.gripper_target = np.zeros(robot.n_arms)
        self._finger_ctrl = np.array([a.gripper.open_m / 2 for a in robot.arms])

    # ----------------------------------------------------------------- time and state

    @property
    def time_ns(self) -> int:
        """Simulated time since the last reset [ns] (an exact multiple of the 2 ms step)."""
        return self._steps * self._dt_ns

    @property
    def physics_hz(self) -> float:
        return 1.0 / self.dt_s

    def reset(self, q: np.ndarray | None = None, gripper: np.ndarray | None = None) -> None:
        """Physics back to t = 0 with the arms at `q` (default home) and grippers at `gripper` (default open)."""
        mujoco.mj_resetData(self.model, self.data)
        self._steps = 0
        q = self.robot.q_home if q is None else q
        g = np.zeros(self.robot.n_arms) if gripper is None else gripper
        q, g = self._check(q, g)
        self.data.qpos[self._qadr] = q
        widths = np.array([a.gripper.width_m(gk) for a, gk in zip(self.robot.arms, g, strict=True)])
        self.data.qpos[self._finger_qadr] = (widths / 2)[:, None]
        self._finger_ctrl = widths / 2
        self.set_targets(q, g)
        self._apply_gripper(0)
        mujoco.mj_forward(self.model, self.data)

    def _check(self, q: np.ndarray, gripper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        g = np.asarray(gripper, dtype=np.float64).reshape(-1)
        if q.shape != (self.robot.n_joints,) or g.shape != (self.robot.n_arms,):
            raise SimError(
                f"targets have shapes q {q.shape}, gripper {g.shape}; expected ({self.robot.n_joints},), ({self.robot.n_arms},)"
            )
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(g))):
            raise SimError(f"targets must be finite, got q={q.tolist()} gripper={g.tolist()}")
        return q, g

    def set_targets(self, q: np.ndarray, gripper: np.ndarray) -> None:
        """Joint position targets (n_total,) [rad] and gripper commands (n_arms,) in [0, 1], clipped to the limits."""
        q, g = self._check(q, gripper)
        self.q_target = np.clip(q, self._q_min, self._q_max)
        self.gripper_target = np.clip(g, 0.0, 1.0)
        self.data.ctrl[self._act] = self.q_target

    def _apply_gripper(self, n_steps: int) -> None:
        """Move each finger's setpoint toward its target at most max_speed / 2 [m/s] over `n_steps` steps."""
        for k, arm in enumerate(self.robot.arms):
            goal = arm.gripper.width_m(self.gripper_target[k]) / 2
            step = arm.gripper.max_speed / 2 * self.dt_s * n_steps
            cur = self._finger_ctrl[k] if n_steps else goal
            self._finger_ctrl[k] = cur + np.clip(goal - cur, -step, step)
            self.data.ctrl[self._finger_act[k]] = self._finger_ctrl[k]

    def step(self) -> None:
        """Advance one physics step (dt_s = 2 ms), then run the monitors."""
        self._apply_gripper(1)
        mujoco.mj_step(self.model, self.data)
        self._steps += 1
        for m in self._monitors:
            m(self)

    def step_control(self, q: np.ndarray, gripper: np.ndarray, n_substeps: int) -> None:
        """Set targets and advance `n_substeps` physics steps in one call; monitors run once at the end."""
        if n_substeps < 1:
            raise SimError(f"n_substeps must be >= 1, got {n_substeps}")
        self.set_targets(q, gripper)
        self._apply_gripper(int(n_substeps))
        mujoco.mj_step(self.model, self.data, nstep=int(n_substeps))
        self._steps += int(n_substeps)
        for m in self._monitors:
            m(self)

    def add_monitor(self, fn: Callable[[SimWorld], None]) -> None:
        """Call ``fn(world)`` after every :meth:`step` / :meth:`step_control`."""
        self._monitors.append(fn)

    def q(self) -> np.ndarray:
        """Measured joint positions (n_total,) [rad]."""
        return self.data.qpos[self._qadr].copy()

    def gripper(self) -> np.ndarray:
        """Measured gripper closure (n_arms,) in [0, 1] (0 open) from the finger positions."""
        widths = self.data.qpos[self._finger_qadr].sum(axis=1)
        return np.array([a.gripper.command(w) for a, w in zip(self.robot.arms, widths, strict=True)], dtype=np.float64)

    def joint_state(self) -> JointState:
        """Measured state as a :class:`dfmp.messages.JointState` stamped with :attr:`time_ns`."""
        return JointState(
            stamp_ns=self.time_ns,
            names=self.robot.joint_names,
            position=self.data.qpos[self._qadr].copy(),
            velocity=self.data.qvel[self._vadr].copy(),
            effort=self.data.actuator_force[self._act].copy(),
            gripper=self.gripper(),
        )

    @property
    def ee_site_ids(self) -> np.ndarray:
        """(n_arms,) MuJoCo site ids of the TCPs."""
        return self._ee_sites

    def ee_pose(self) -> np.ndarray:
        """TCP poses (n_arms, 7) xyz [m] + wxyz in the world (= robot) frame, from MuJoCo."""
        out = np.empty((self.robot.n_arms, 7))
        for k, s in enumerate(self._ee_sites):
            out[k, :3] = self.data.site_xpos[s]
            out[k, 3:] = mat_to_quat_wxyz(self.data.site_xmat[s].reshape(3, 3))
        return out

    def body_pose(self, name: str) -> np.ndarray:
        """Pose (7,) xyz [m] + wxyz of body `name` in the world frame."""
        i = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise SimError(f"body {name!r} not in the scene")
        return np.concatenate([self.data.xpos[i], self.data.xquat[i]])

    def geom_ids(self, names: list[str]) -> np.ndarray:
        """Geom ids (k,) for geom names; unknown names raise :class:`SimError`."""
        ids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names]
        bad = [n for n, i in zip(names, ids, strict=True) if i < 0]
        if bad:
            raise SimError(f"geoms {bad} not in the scene")
        return np.array(ids)

    def body_geom_ids(self, body_prefix: str = "") -> np.ndarray:
        """Ids of every geom on a body whose name starts with `body_prefix` and belongs to the robot."""
        ids = [g for g in range(self.model.ngeom) if self.model.geom_contype[g] == ROBOT_CONTYPE]
        if body_prefix:
            ids = [g for g in ids if mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, self.model.geom_bodyid[g]).startswith(body_prefix)]
        return np.array(ids)

    def in_contact(self, geoms_a: np.ndarray, geoms_b: np.ndarray) -> bool:
        """True if any active contact joins a geom of `geoms_a` with one of `geoms_b`."""
        n = self.data.ncon
        if n == 0:
            return False
        g1 = self.data.contact.geom1[:n]
        g2 = self.data.contact.geom2[:n]
        a1, b1 = np.isin(g1, geoms_a), np.isin(g2, geoms_b)
        a2, b2 = np.isin(g2, geoms_a), np.isin(g1, geoms_b)
        return bool(np.any((a1 & b1) | (a2 & b2)))

    # ----------------------------------------------------------------- rendering

    def render(self, camera: str, size: tuple[int, int] = (96, 96)) -> np.ndarray:
        """RGB image (H, W, 3) uint8 from `camera`, size (H, W) [px]; needs an offscreen GL (MUJOCO_GL=egl)."""
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            have = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise SimError(f"camera {camera!r} not in this scene; it has {have}")
        h, w = int(size[0]), int(size[1])
        r = self._renderers.get((h, w))
        if r is None:
            r = mujoco.Renderer(self.model, height=h, width=w)
            self._renderers[(h, w)] = r
        r.update_scene(self.data, camera=cid)
        return r.render().copy()

    def close(self) -> None:
        """Release the offscreen renderers."""
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
