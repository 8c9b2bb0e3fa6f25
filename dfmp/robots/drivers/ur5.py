"""UR5 backend over ur-rtde: ``servoJ`` streaming at 500 Hz, state from ``RTDEReceiveInterface``.

The ur-rtde client (``rtde_control``, ``rtde_receive``; ``pip install dfmp[ur5]``) is imported in
:meth:`UR5Driver.connect`, never at module level. Tests pass an :class:`RtdeApi` holding fakes of
the two classes (same constructor and method signatures) instead of the real ones.

Per cycle the backend sends ONE dense target (put :class:`dfmp.robots.driver.SafeDriver` in front):

    servoJ(q, speed, acceleration, time=dt, lookahead_time, gain)

``speed``/``acceleration`` are unused by ur-rtde's servoJ; ``time`` is the cycle (2 ms at 500 Hz);
``lookahead_time`` in [0.03, 0.2] s smooths, ``gain`` in [100, 2000] is the proportional gain.
``hold()`` calls ``servoStop(a)``, which decelerates the arm at ``a`` [rad/s^2].

The optional Robotiq gripper speaks the URCap socket protocol (port 63352, ASCII lines):
``SET ACT 1`` / ``SET GTO 1`` / ``SET SPE n`` / ``SET FOR n`` / ``SET POS n`` (n in 0..255, 0 open,
255 closed) each answered ``ack``; ``GET POS`` answered ``POS n``.
"""

from __future__ import annotations

import socket
import threading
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
class RtdeApi:
    """The two ur-rtde classes the driver uses: ``control(host, frequency)``, ``receive(host, frequency)``."""

    control: Callable[..., Any]
    receive: Callable[..., Any]


def load_ur_rtde() -> RtdeApi:
    """The real ur-rtde classes; :class:`DriverError` if ur-rtde is not installed."""
    try:
        import rtde_control
        import rtde_receive
    except ImportError as e:
        raise DriverError(f"the ur5 driver needs ur-rtde (pip install 'dfmp[ur5]'): {e}") from None
    return RtdeApi(control=rtde_control.RTDEControlInterface, receive=rtde_receive.RTDEReceiveInterface)


ROBOTIQ_PORT = 63352


class RobotiqGripper:
    """Robotiq 2F gripper over the URCap socket: commands in [0, 1] (0 open, 1 closed).

    Args:
        host: the UR controller's address.
        port: the URCap's socket port (63352).
        speed, force: 0..255 as the gripper expects.
        timeout_s: socket timeout [s].
    """

    def __init__(self, host: str, port: int = ROBOTIQ_PORT, speed: int = 255, force: int = 100, timeout_s: float = 1.0) -> None:
        for name, v in (("speed", speed), ("force", force)):
            if not (0 <= int(v) <= 255):
                raise DriverError(f"Robotiq {name} must be in 0..255, got {v!r}")
        self.host, self.port = host, int(port)
        self.speed, self.force, self.timeout_s = int(speed), int(force), float(timeout_s)
        self._sock: socket.socket | None = None
        self._buf = b""
        self._lock = threading.Lock()
        self.position = 0.0

    def connect(self) -> None:
        """Open the socket, activate, and set speed and force."""
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except OSError as e:
            raise DriverError(f"cannot reach the Robotiq gripper at {self.host}:{self.port}: {e}") from None
        for cmd in ("SET ACT 1", "SET GTO 1", f"SET SPE {self.speed}", f"SET FOR {self.force}"):
            self._ack(cmd)

    def _line(self, cmd: str) -> str:
        if self._sock is None:
            raise DriverError("Robotiq gripper is not connected")
        with self._lock:
            self._sock.sendall(cmd.encode("ascii") + b"\n")
            while b"\n" not in self._buf:
                chunk = self._sock.recv(1024)
                if not chunk:
                    raise DriverError(f"Robotiq gripper closed the connection after {cmd!r}")
                self._buf += chunk
            line, self._buf = self._buf.split(b"\n", 1)
        return line.decode("ascii", "replace").strip()

    def _ack(self, cmd: str) -> None:
        reply = self._line(cmd)
        if reply != "ack":
            raise DriverError(f"Robotiq gripper answered {reply!r} to {cmd!r} (expected 'ack')")

    def move(self, command: float) -> None:
        """Go to ``command`` in [0, 1] (blocks for one round trip), then read the position back."""
        self._ack(f"SET POS {int(round(np.clip(command, 0.0, 1.0) * 255))}")
        self.position = self.read_position()

    def read_position(self) -> float:
        """Measured opening in [0, 1]."""
        reply = self._line("GET POS")
        parts = reply.split()
        if len(parts) != 2 or parts[0] != "POS" or not parts[1].isdigit():
            raise DriverError(f"Robotiq gripper answered {reply!r} to 'GET POS'")
        return int(parts[1]) / 255.0

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None


@register_driver("ur5")
class UR5Driver(Driver):
    """UR5 via ur-rtde ``servoJ`` (one dense target per call, at ``rate_hz``).

    Args:
        host: the UR controller's address.
        spec: the robot spec; ``get_robot_spec("ur5")`` when None.
        rtde: the ur-rtde classes; :func:`load_ur_rtde` (the real library) when None.
        robotiq: also drive a Robotiq gripper over its socket (a :class:`RobotiqGripper`, or True for defaults).
        lookahead_time_s: servoJ look-ahead in [0.03, 0.2] s.
        gain: servoJ proportional gain in [100, 2000].
        stop_deceleration: ``servoStop`` deceleration [rad/s^2] used by :meth:`hold`.
        rtde_frequency: RTDE update rate passed to both interfaces [Hz]; -1 lets ur-rtde pick the
            controller's own (500 on e-Series, 125 on CB3, where extra servo targets are overwritten).
    """

    def __init__(
        self,
        host: str = "192.168.1.10",
        spec: RobotSpec | None = None,
        rtde: RtdeApi | None = None,
        robotiq: RobotiqGripper | bool = False,
        lookahead_time_s: float = 0.1,
        gain: float = 300.0,
        stop_deceleration: float = 4.0,
        rtde_frequency: float = -1.0,
    ) -> None:
        if not (0.03 <= lookahead_time_s <= 0.2):
            raise DriverError(f"servoJ lookahead_time_s must be in [0.03, 0.2] s, got {lookahead_time_s!r}")
        if not (100.0 <= gain <= 2000.0):
            raise DriverError(f"servoJ gain must be in [100, 2000], got {gain!r}")
        self.spec = spec if spec is not None else get_robot_spec("ur5")
        if self.spec.n_arms != 1 or self.spec.n_joints != 6:
            raise DriverError(f"the ur5 driver drives one 6-joint arm, spec {self.spec.name!r} has {self.spec.n_joints} joints")
        self.host = host
        self.rate_hz = float(self.spec.driver_hz)
        self._names = self.spec.joint_names
        self.dt_s = 1.0 / self.rate_hz
        self.lookahead_time_s = float(lookahead_time_s)
        self.gain = float(gain)
        self.stop_deceleration = float(stop_deceleration)
        self.rtde_frequency = float(rtde_frequency)
        self._api = rtde
        self._gripper = RobotiqGripper(host) if robotiq is True else (robotiq or None)
        self._worker: GripperWorker | None = None
        self._c: Any = None
        self._r: Any = None
        self._clock = WallClock()
        self.servo_calls = 0
        self.servo_failures = 0
        self._failures_in_row = 0
        self.max_failures_in_row = 25  # 50 ms at 500 Hz

    def connect(self) -> None:
        api = self._api if self._api is not None else load_ur_rtde()
        try:
            self._c = api.control(self.host, self.rtde_frequency)
            self._r = api.receive(self.host, self.rtde_frequency)
        except (RuntimeError, OSError) as e:
            self._c = self._r = None
            raise DriverError(f"cannot connect to the UR5 at {self.host}: {e}") from None
        if self._gripper is not None:
            self._gripper.connect()
            self._worker = GripperWorker(self._gripper.move, name="robotiq")

    def _need(self) -> Any:
        if self._c is None:
            raise DriverError("the ur5 driver is not connected (call connect())")
        return self._c

    def read_state(self) -> JointState:
        self._need()
        q = np.asarray(self._r.getActualQ(), dtype=float)
        qd = np.asarray(self._r.getActualQd(), dtype=float)
        grip = np.array([self._gripper.position]) if self._gripper is not None else np.zeros(1)
        return JointState(self._clock.now_ns(), self._names, q, qd, np.zeros(6), grip)

    def command(self, q: np.ndarray, gripper: np.ndarray | None = None) -> None:
        c = self._need()
        ok = c.servoJ([float(x) for x in q], 0.5, 0.5, self.dt_s, self.lookahead_time_s, self.gain)
        self.servo_calls += 1
        if ok is False:
            self.servo_failures += 1
            self._failures_in_row += 1
            if self._failures_in_row >= self.max_failures_in_row:
                raise DriverError(
                    f"UR5 at {self.host}: servoJ refused {self._failures_in_row} targets in a row "
                    "(protective stop or remote control lost?); check the teach pendant"
                )
        else:
            self._failures_in_row = 0
        if self._worker is not None and gripper is not None and len(gripper):
            self._worker.set(float(gripper[0]))

    def hold(self) -> None:
        if self._c is not None:
            self._c.servoStop(self.stop_deceleration)

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()
            self._worker = None
        if self._gripper is not None:
            self._gripper.close()
        if self._c is not None:
            try:
                self._c.servoStop(self.stop_deceleration)
                self._c.stopScript()
            finally:
                self._c.disconnect()
                self._c = None
        if self._r is not None:
            self._r.disconnect()
            self._r = None

    def __repr__(self) -> str:
        return f"UR5Driver({self.host!r}, {self.rate_hz:g} Hz, connected={self._c is not None})"
