"""Robot specifications: joint names, limits, home pose, end-effector frame, gripper, driver rate.

Everything else (kinematics, IK, the MuJoCo model, drivers, safety, the interpolator) reads limits
from here. A :class:`RobotSpec` is one or more :class:`ArmSpec` under one namespace, so a bimanual
robot is a composition of single arms, not a rewrite.

Action layout in joint space, per arm then concatenated over arms::

    [q_1 .. q_n, gripper]   q [rad], gripper in [0, 1] (0 open, 1 closed)

Usage::

    from dfmp.robots.spec import get_robot_spec
    spec = get_robot_spec("ur5")
    spec.n_joints, spec.q_min, spec.action_dim_joint     # 6, (6,) [rad], 7

Each robot is one module of :mod:`dfmp.robots.models` (spec with the manufacturers' limits, each
citing its source; URDF description; leader defaults), registered with :func:`register_robot`; its
real driver is the backend registered under the robot's name (:mod:`dfmp.robots.driver`). A robot from another distribution is a module named in the ``dfmp.robots``
entry-point group (:data:`PLUGIN_GROUP`); it is imported with the built-in ones on first lookup.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from dfmp.registry import Registry
from dfmp.robots.errors import RobotError, UnknownRobotError


def _vec(x: object, name: str, n: int) -> np.ndarray:
    v = np.array(x, dtype=np.float64).reshape(-1)
    if v.shape != (n,):
        raise RobotError(f"{name} has shape {v.shape}, expected ({n},)")
    if not np.all(np.isfinite(v)):
        raise RobotError(f"{name} must be finite, got {v}")
    v.setflags(write=False)
    return v


@dataclass(frozen=True)
class GripperSpec:
    """A parallel-jaw gripper, commanded in [0, 1] (0 open, 1 closed).

    Attributes:
        open_m: jaw width when fully open [m].
        closed_m: jaw width when fully closed [m] (< open_m).
        max_speed: maximum jaw width rate [m/s].
    """

    open_m: float
    closed_m: float
    max_speed: float

    def __post_init__(self) -> None:
        if not (0.0 <= self.closed_m < self.open_m):
            raise RobotError(f"gripper needs 0 <= closed_m < open_m, got closed_m={self.closed_m}, open_m={self.open_m}")
        if not self.max_speed > 0.0:
            raise RobotError(f"gripper max_speed must be > 0 [m/s], got {self.max_speed}")

    def width_m(self, command: float | np.ndarray) -> float | np.ndarray:
        """Jaw width [m] for a command in [0, 1] (clipped)."""
        c = np.clip(command, 0.0, 1.0)
        return self.open_m + c * (self.closed_m - self.open_m)

    def command(self, width_m: float | np.ndarray) -> float | np.ndarray:
        """Command in [0, 1] for a jaw width [m] (clipped)."""
        return np.clip((width_m - self.open_m) / (self.closed_m - self.open_m), 0.0, 1.0)


@dataclass(frozen=True)
class ArmDescription:
    """How an arm's models (pin, MuJoCo) are made from its URDF.

    Attributes:
        urdf: path of the URDF relative to example-robot-data's ``robots/`` folder.
        tcp_parent: frame/body the TCP hangs from when the URDF has no TCP frame, else None.
        tcp_offset_m: (3,) TCP position in ``tcp_parent`` [m] (ignored when tcp_parent is None).
        remove_bodies: URDF bodies removed from the MuJoCo model (replaced by our gripper).
        mount_body: body the gripper housing is attached to in MuJoCo (None: no housing geom).
    """

    urdf: str
    tcp_parent: str | None = None
    tcp_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    remove_bodies: tuple[str, ...] = ()
    mount_body: str | None = None


@dataclass(frozen=True)
class ArmSpec:
    """One arm with its gripper.

    Attributes:
        name: arm model name ("ur5", "panda"); names the MuJoCo model.
        joint_names: (n,) names of the actuated joints in the URDF, base to tip.
        q_min, q_max: (n,) position limits [rad].
        v_max: (n,) velocity limits [rad/s].
        a_max: (n,) acceleration limits [rad/s^2].
        j_max: (n,) jerk limits [rad/s^3].
        q_home: (n,) home configuration [rad], inside the limits.
        ee_frame: tool centre point frame (between the fingertips) in the pin model and, as a site,
            in the MuJoCo model; z points along the approach direction.
        gripper: the parallel-jaw gripper on this arm.
        driver_hz: rate of the real driver [Hz] (UR5 servoJ 500, Franka 1000; the sim runs 500).
        description: where the URDF is and how the TCP and gripper attach (:class:`ArmDescription`).
        mount_xyz: (3,) arm base position in the robot frame [m].
        mount_yaw_rad: arm base rotation about the robot frame's z axis [rad].
        prefix: name prefix of this arm's joints/frames inside a multi-arm model ("" for single arms).
    """

    name: str
    joint_names: tuple[str, ...]
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    j_max: np.ndarray
    q_home: np.ndarray
    ee_frame: str
    gripper: GripperSpec
    driver_hz: float
    description: ArmDescription
    mount_xyz: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mount_yaw_rad: float = 0.0
    prefix: str = ""

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        if n == 0:
            raise RobotError(f"arm {self.name!r} needs at least one joint")
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        for attr in ("q_min", "q_max", "v_max", "a_max", "j_max", "q_home"):
            object.__setattr__(self, attr, _vec(getattr(self, attr), f"{self.name}.{attr}", n))
        object.__setattr__(self, "mount_xyz", _vec(self.mount_xyz, f"{self.name}.mount_xyz", 3))
        if np.any(self.q_min >= self.q_max):
            raise RobotError(f"{self.name}: q_min must be < q_max, got {self.q_min} / {self.q_max}")
        for attr in ("v_max", "a_max", "j_max"):
            if np.any(getattr(self, attr) <= 0):
                raise RobotError(f"{self.name}.{attr} must be > 0, got {getattr(self, attr)}")
        if np.any(self.q_home < self.q_min) or np.any(self.q_home > self.q_max):
            raise RobotError(f"{self.name}.q_home {self.q_home} is outside [{self.q_min}, {self.q_max}]")
        if not self.driver_hz > 0:
            raise RobotError(f"{self.name}.driver_hz must be > 0, got {self.driver_hz}")

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)


@dataclass(frozen=True)
class RobotSpec:
    """One or more arms under one robot namespace; array properties concatenate over arms.

    Attributes:
        name: registered robot name ("ur5", "panda", "panda_bimanual").
        arms: the arms, in action-layout order.
    """

    name: str
    arms: tuple[ArmSpec, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "arms", tuple(self.arms))
        if not self.arms:
            raise RobotError(f"robot {self.name!r} needs at least one arm")
        names = self.joint_names
        if len(set(names)) != len(names):
            raise RobotError(f"robot {self.name!r} has duplicate joint names {names}; give arms a prefix")

    def _cat(self, attr: str) -> np.ndarray:
        v = np.concatenate([getattr(a, attr) for a in self.arms])
        v.setflags(write=False)
        return v

    @property
    def joint_names(self) -> tuple[str, ...]:
        """(n_total,) joint names, prefixed per arm."""
        return tuple(a.prefix + j for a in self.arms for j in a.joint_names)

    @property
    def q_min(self) -> np.ndarray:
        return self._cat("q_min")

    @property
    def q_max(self) -> np.ndarray:
        return self._cat("q_max")

    @property
    def v_max(self) -> np.ndarray:
        return self._cat("v_max")

    @property
    def a_max(self) -> np.ndarray:
        return self._cat("a_max")

    @property
    def j_max(self) -> np.ndarray:
        return self._cat("j_max")

    @property
    def q_home(self) -> np.ndarray:
        return self._cat("q_home")

    @property
    def n_joints(self) -> int:
        return sum(a.n_joints for a in self.arms)

    @property
    def n_arms(self) -> int:
        return len(self.arms)

    @property
    def action_dim_joint(self) -> int:
        """Joint-space action size: sum over arms of (n_i + 1) — joints then gripper, per arm."""
        return sum(a.n_joints + 1 for a in self.arms)

    @property
    def driver_hz(self) -> float:
        """Rate of the slowest arm's real driver [Hz]."""
        return min(a.driver_hz for a in self.arms)

    def joint_slices(self) -> tuple[slice, ...]:
        """Per arm, the slice of that arm's joints in a (n_total,) joint vector."""
        out, i = [], 0
        for a in self.arms:
            out.append(slice(i, i + a.n_joints))
            i += a.n_joints
        return tuple(out)

    def split_action(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Split a joint-space action (..., action_dim_joint) into q (..., n_total) and gripper (..., n_arms)."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape[-1] != self.action_dim_joint:
            raise RobotError(f"action has last dim {action.shape[-1]}, expected {self.action_dim_joint}")
        qs, gs, i = [], [], 0
        for a in self.arms:
            qs.append(action[..., i : i + a.n_joints])
            gs.append(action[..., i + a.n_joints : i + a.n_joints + 1])
            i += a.n_joints + 1
        return np.concatenate(qs, axis=-1), np.concatenate(gs, axis=-1)

    def join_action(self, q: np.ndarray, gripper: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`split_action`: q (..., n_total), gripper (..., n_arms) -> (..., action_dim_joint)."""
        q = np.asarray(q, dtype=np.float64)
        g = np.asarray(gripper, dtype=np.float64)
        if q.shape[-1] != self.n_joints or g.shape[-1] != self.n_arms:
            raise RobotError(f"q/gripper last dims {q.shape[-1]}/{g.shape[-1]}, expected {self.n_joints}/{self.n_arms}")
        parts = []
        for k, sl in enumerate(self.joint_slices()):
            parts += [q[..., sl], g[..., k : k + 1]]
        return np.concatenate(parts, axis=-1)


# --------------------------------------------------------------------------- registry

PLUGIN_GROUP = "dfmp.robots"
"""Entry-point group of robot modules from other distributions (``name = "pkg.module"``)."""


@dataclass(frozen=True)
class RobotEntry:
    """One registered robot: how to build its spec and what else dfmp needs to know about it.

    Attributes:
        name: the registered robot name.
        build: zero-argument factory returning the :class:`RobotSpec`.
        leaders: per leader kind (``"gello"``), that leader's default configuration for this robot
            as plain data (the leader package parses it).
    """

    name: str
    build: Callable[[], RobotSpec]
    leaders: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "leaders", MappingProxyType({k: MappingProxyType(dict(v)) for k, v in self.leaders.items()}))


ROBOTS: Registry[RobotEntry] = Registry("robot", error=UnknownRobotError, package="dfmp.robots.models",
                                        plugins=PLUGIN_GROUP)
"""Robots by name: the :mod:`dfmp.robots.models` modules and the ``dfmp.robots`` plugins register on first lookup."""


def register_robot(name: str, *, leaders: Mapping[str, Mapping[str, Any]] | None = None
                   ) -> Callable[[Callable[[], RobotSpec]], Callable[[], RobotSpec]]:
    """Decorator on a zero-argument factory returning the :class:`RobotSpec` called ``name``.

    ``leaders`` holds each leader's default configuration for it (see :class:`RobotEntry`). The real
    robot's driver is the backend registered under the robot's name (``@register_driver("franka",
    "panda")``: a driver names the robots it drives as aliases). Returns the factory unchanged.
    """

    def deco(build: Callable[[], RobotSpec]) -> Callable[[], RobotSpec]:
        ROBOTS.register(name, name_attr=None)(RobotEntry(name, build, leaders or {}))
        return build

    return deco


def robot_entry(name: str) -> RobotEntry:
    """The :class:`RobotEntry` registered as ``name``; unknown names raise :class:`UnknownRobotError`."""
    return ROBOTS.get(name)


def get_robot_spec(name: str) -> RobotSpec:
    """The registered :class:`RobotSpec` called `name`; unknown names raise :class:`UnknownRobotError`."""
    spec = ROBOTS.get(name).build()
    if spec.name != name:
        raise RobotError(f"robot {name!r} is registered with a factory that builds {spec.name!r}")
    return spec


def robots_driven_by(driver: str) -> tuple[str, ...]:
    """Names of the robots whose real driver is the backend registered as ``driver`` (sorted)."""
    from dfmp.robots.driver import DRIVERS

    cls = DRIVERS.get(driver)
    return tuple(n for n in ROBOTS if n in DRIVERS and DRIVERS.get(n) is cls)
