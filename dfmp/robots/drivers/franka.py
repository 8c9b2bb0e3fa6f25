"""Franka Panda backend over panda-python (libfranka 0.9): a joint-position controller fed at 1 kHz.

panda-python (``pip install dfmp[franka]``) is imported in :meth:`FrankaDriver.connect`, never at
module level. Tests pass a :class:`PandaApi` holding fakes of the three things used:

    panda = panda_py.Panda(host); panda.recover()
    ctrl = panda_py.controllers.JointPosition(); panda.start_controller(ctrl)
    ctrl.set_control(q (7,), dq (7,))        # every cycle; libfranka's own 1 kHz loop tracks it
    panda.get_state() -> .q, .dq, .tau_J     # libfranka RobotState
    panda.stop_controller()
    gripper = panda_py.libfranka.Gripper(host): move(width_m, speed_mps), grasp(width_m, speed_mps, force_n,
        epsilon_inner, epsilon_outer), read_once().width, stop()

libfranka's gripper calls block until the motion ends, so they run on a :class:`GripperWorker`
thread: closing (command >= 0.5) is a ``grasp`` (it holds an object with ``force_n``), opening a ``move``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dfmp.clock import WallClock
from dfmp.messages import JointState
from dfmp.robots.driver import Driver, DriverError, register_driver
from dfmp.robots.drivers.gripper_worker import GripperWorker
from dfmp.robots.spec import RobotSpec, get_robot_spec


@dataclass(frozen=True)
class PandaApi:
    """The panda-python entry points the driver uses (real or fake)."""

    panda: Callable[[str], Any]
    joint_position_controller: Callable[[], Any]
    gripper: Callable[[str], Any] | None = None


def load_panda_py() -> PandaApi:
    """The real panda-python entry points; :class:`DriverError` if it is not installed."""
    try:
        import panda_py
        from panda_py import controllers, libfranka
    except ImportError as e:
        raise DriverError(f"the franka driver needs panda-python (pip install 'dfmp[franka]'): {e}") from None
    return PandaApi(panda=panda_py.Panda, joint_position_controller=controllers.JointPosition, gripper=libfranka.Gripper)


@register_driver("franka", "panda")
class FrankaDriver(Driver):
    """Franka Panda via panda-python's ``JointPosition`` controller (one dense target per call).

    Args:
        host: the robot's (FCI) address.
        spec: the robot spec; ``get_robot_spec("panda")`` when None.
        api: panda-python's entry points; :func:`load_panda_py` (the real library) when None.
        use_gripper: drive the Franka Hand too.
        grasp_force_n: force of a closing grasp [N].
    """

    def __init__(
        self,
        host: str = "172.16.0.2",
        spec: RobotSpec | None = None,
        api: PandaApi | None = None,
        use_gripper: bool = True,
        grasp_force_n: float = 20.0,
    ) -> None:
        self.spec = spec if spec is not None else get_robot_spec("panda")
        if self.spec.n_arms != 1 or self.spec.n_joints != 7:
            raise DriverError(f"the franka driver drives one 7-joint arm, spec {self.spec.name!r} has {self.spec.n_joints} joints")
        if not (0.0 < grasp_force_n <= 70.0):
            raise DriverError(f"grasp_force_n must be in (0, 70] N (Franka Hand continuous force), got {grasp_force_n!r}")
        self.host = host
        self.rate_hz = float(self.spec.driver_hz)
        self._names = self.spec.joint_names
        self.dt_s = 1.0 / self.rate_hz
        self.use_gripper = use_gripper
        self.grasp_force_n = float(grasp_force_n)
        self._api = api
        self._panda: Any = None
        self._ctrl: Any = None
        self._gripper: Any = None
        self._worker: GripperWorker | None = None
        self._gripper_pos = 0.0
        self._q_last: np.ndarray | None = None
        self._clock = WallClock()
        self.control_calls = 0

    def connect(self) -> None:
        api = self._api if self._api is not None else load_panda_py()
        try:
            self._panda = api.panda(self.host)
            self._panda.recover()
            self._ctrl = api.joint_position_controller()
            self._panda.start_controller(self._ctrl)
        except (RuntimeError, OSError) as e:
            self._panda = self._ctrl = None
            raise DriverError(f"cannot connect to the Panda at {self.host}: {e}") from None
        if self.use_gripper and api.gripper is not None:
            self._gripper = api.gripper(self.host)
            self._worker = GripperWorker(self._move_gripper, name="franka-hand")

    def _move_gripper(self, command: float) -> None:
        g = self.spec.arms[0].gripper
        width = float(g.width_m(command))
        if command >= 0.5:
            self._gripper.grasp(width, g.max_speed, self.grasp_force_n, 0.1, 0.1)
        else:
            self._gripper.move(width, g.max_speed)
        self._gripper_pos = float(g.command(self._gripper.read_once().width))

    def _need(self) -> Any:
        if self._ctrl is None:
            raise DriverError("the franka driver is not connected (call connect())")
        return self._ctrl

    def read_state(self) -> JointState:
        self._need()
        st = self._panda.get_state()
        return JointState(
            self._clock.now_ns(),
            self._names,
            np.asarray(st.q, dtype=float),
            np.asarray(st.dq, dtype=float),
            np.asarray(st.tau_J, dtype=float),
            np.array([self._gripper_pos]),
        )

    def command(self, q: np.ndarray, gripper: np.ndarray | None = None) -> None:
        ctrl = self._need()
        q = np.asarray(q, dtype=float)
        dq = np.zeros(7) if self._q_last is None else (q - self._q_last) / self.dt_s
        ctrl.set_control(q, dq)
        self._q_last = q
        self.control_calls += 1
        if self._worker is not None and gripper is not None and len(gripper):
            self._worker.set(float(gripper[0]))

    def hold(self) -> None:
        if self._ctrl is not None:
            q = self._q_last if self._q_last is not None else np.asarray(self._panda.get_state().q, dtype=float)
            self._ctrl.set_control(q, np.zeros(7))

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()
            self._worker = None
        if self._panda is not None:
            try:
                self._panda.stop_controller()
            finally:
                self._panda = self._ctrl = None
        if self._gripper is not None:
            try:
                self._gripper.stop()
            finally:
                self._gripper = None

    def __repr__(self) -> str:
        return f"FrankaDriver({self.host!r}, {self.rate_hz:g} Hz, connected={self._ctrl is not None})"
