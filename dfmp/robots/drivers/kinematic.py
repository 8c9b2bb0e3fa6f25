"""An ideal, hardware-free backend: the joints are exactly where they were last commanded.

For dry runs of a whole node graph (``dfmp`` processes over Zenoh with no robot and no MuJoCo)
and for tests of the robot node. Velocities are the finite difference of the last two targets;
the gripper follows its command at once. Nothing is imported beyond numpy.
"""

from __future__ import annotations

import numpy as np

from dfmp.clock import Clock, WallClock
from dfmp.messages import JointState
from dfmp.robots.driver import Driver, DriverError, register_driver
from dfmp.robots.spec import RobotSpec, get_robot_spec


@register_driver("kinematic")
class KinematicDriver(Driver):
    """A perfect position servo at ``spec.driver_hz``.

    Args:
        robot: robot name, used when ``spec`` is None.
        spec: the robot spec.
        q0: (n,) start configuration [rad]; ``spec.q_home`` when None.
        clock: stamps the states; :class:`WallClock` when None.
    """

    stands_in = True

    def __init__(self, robot: str = "ur5", spec: RobotSpec | None = None, q0: np.ndarray | None = None, clock: Clock | None = None) -> None:
        self.spec = spec if spec is not None else get_robot_spec(robot)
        self.rate_hz = float(self.spec.driver_hz)
        self._names = self.spec.joint_names
        self._clock = clock if clock is not None else WallClock()
        q = self.spec.q_home if q0 is None else np.asarray(q0, dtype=float)
        if q.shape != (self.spec.n_joints,):
            raise DriverError(f"q0 has shape {q.shape}, expected ({self.spec.n_joints},)")
        self._q = np.array(q, dtype=float)
        self._qd = np.zeros(self.spec.n_joints)
        self._g = np.zeros(self.spec.n_arms)
        self._connected = False
        self.commands = 0

    def connect(self) -> None:
        self._connected = True

    def read_state(self) -> JointState:
        if not self._connected:
            raise DriverError("the kinematic driver is not connected (call connect())")
        return JointState(self._clock.now_ns(), self._names, self._q.copy(), self._qd.copy(), np.zeros(self.spec.n_joints), self._g.copy())

    def command(self, q: np.ndarray, gripper: np.ndarray | None = None) -> None:
        if not self._connected:
            raise DriverError("the kinematic driver is not connected (call connect())")
        q = np.asarray(q, dtype=float)
        self._qd = (q - self._q) * self.rate_hz
        self._q = q.copy()
        if gripper is not None and len(gripper):
            self._g = np.asarray(gripper, dtype=float).copy()
        self.commands += 1

    def hold(self) -> None:
        self._qd = np.zeros(self.spec.n_joints)

    def close(self) -> None:
        self._connected = False
