"""SpaceMouse leader: a 3Dconnexion SpaceMouse's 6 axes move the TCP at a speed; mink IK follows.

The device is read through ``pyspacemouse`` 2.x (optional extra ``dfmp[spacemouse]``), which reads its HID
reports through ``easyhid`` and the system's hidapi library (Debian/Ubuntu: ``libhidapi-hidraw0``). It is
opened with the ROS axis convention (x forward, away from the operator; y left; z up — like a robot's base
frame); each ``read()`` takes one HID report and returns the device's state (``t, x, y, z, roll, pitch, yaw,
buttons``, axes in [-1, 1]). Each leader read drains the reports that arrived since the last one (so a
100 Hz leader never lags a 125 Hz device); the latest state sets the TCP's speed
(:class:`~dfmp.collect.leaders.ee.DeflectionSource`: ``speed_mps``, ``speed_rps`` at full deflection, a
``deadband``). Button 0 closes the gripper, button 1 opens it. ``axis_map`` maps device axes to the robot
base frame (default: device x, y, z, roll, pitch, yaw -> base x, y, z, roll, pitch, yaw). A read that fails
(the device unplugged) is a :class:`LeaderError`: the leader node counts it and the robot's watchdog holds.

Opening fails with one line that says what to fix: pyspacemouse or the hidapi library missing, no
SpaceMouse plugged in, or one this user may not open (a udev rule, see the README).
"""

from __future__ import annotations

import contextlib
import io
from typing import Any

import numpy as np

from dfmp.clock import Clock
from dfmp.collect.errors import LeaderError
from dfmp.collect.leaders.base import register_leader
from dfmp.collect.leaders.ee import SPEED_MPS, SPEED_RPS, AxisMap, DeflectionSource, EndEffectorLeader

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
MAX_REPORTS = 32
"""The most HID reports one leader read drains."""


def open_spacemouse() -> Any:
    """Open the first SpaceMouse through pyspacemouse (ROS axes); a :class:`LeaderError` says what to fix."""
    try:
        import pyspacemouse
    except ImportError as exc:
        raise LeaderError(f"the spacemouse leader needs pyspacemouse 2.x: pip install 'dfmp[spacemouse]' ({exc})") from None
    try:
        found = pyspacemouse.get_connected_devices_by_path()
    except (RuntimeError, OSError, AttributeError) as exc:
        raise LeaderError(f"the system's hidapi library is missing ({exc}): install it (Debian/Ubuntu: "
                          "sudo apt install libhidapi-hidraw0)") from None
    if not found:
        raise LeaderError("no SpaceMouse found: plug it in (`lsusb` lists it as 3Dconnexion, vendor 046d or 256f); "
                          "pyspacemouse lists the models it knows with pyspacemouse.get_supported_devices()")
    path, name = sorted(found.items())[0]
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # pyspacemouse prints "<name> found" on open
            return pyspacemouse.open(device=name, axis_convention=pyspacemouse.AxisConvention.ROS)
    except (RuntimeError, OSError, ValueError) as exc:
        raise LeaderError(f"{name} at {path} cannot be opened ({exc}): this user may not read it; add the udev rule "
                          f"of the README ('Leaders without a Gello') and replug, or `sudo chmod a+rw {path}` for now") from None


def _hid_errors() -> tuple[type[BaseException], ...]:
    """What a HID read raises when the device goes away (easyhid's HIDException, hidapi's OSError)."""
    try:
        from easyhid import HIDException
    except ImportError:  # a device handed in by the caller, not read through easyhid
        return (OSError, RuntimeError)
    return (OSError, RuntimeError, HIDException)


class SpaceMouseSource(DeflectionSource):
    """Motions from a pyspacemouse device (anything whose ``read()`` returns such a state, ``close()`` ends it);
    None opens the first SpaceMouse on connect (:func:`open_spacemouse`). Attributes: ``reports``: HID
    reports read."""

    def __init__(self, device: Any = None, speed_mps: float = SPEED_MPS, speed_rps: float = SPEED_RPS,
                 deadband: float = 0.05, axis_map: AxisMap = tuple((i, 1.0) for i in range(6))) -> None:
        super().__init__(axis_map, speed_mps, speed_rps, deadband, close_button=0, open_button=1)
        self.device = device
        self.reports = 0
        self._t: float | None = None  # the stamp of the last state read
        self._opened = False
        self._errors = _hid_errors()

    def connect(self) -> None:
        if self.device is None:
            self.device, self._opened = open_spacemouse(), True

    def close(self) -> None:
        if self._opened:
            self.device.close()
            self.device, self._opened = None, False

    def latest(self) -> tuple[np.ndarray, tuple[int, ...]]:
        """Drain the reports that arrived (up to :data:`MAX_REPORTS`): the latest axes (6,) and buttons."""
        if self.device is None:
            raise LeaderError("spacemouse read before connect")
        for _ in range(MAX_REPORTS):
            try:
                state = self.device.read()  # one report, or none: then the state is current (its stamp t is unchanged)
            except self._errors as exc:
                raise LeaderError(f"SpaceMouse read failed ({exc}): was it unplugged?") from None
            if state.t == self._t:
                break
            self._t = state.t
            self.reports += state.t >= 0  # pyspacemouse stamps its state -1 until the first report
        raw = np.array([float(getattr(state, a)) for a in AXES])
        return raw, tuple(int(b) for b in getattr(state, "buttons", ()))


@register_leader("spacemouse")
class SpaceMouseLeader(EndEffectorLeader):
    """The TCP of ``robot`` driven by a SpaceMouse (see the module docstring).

    Args:
        robot: robot spec name (one arm). device: an open pyspacemouse device (None: open one on connect).
        speed_mps, speed_rps: speed at full deflection [m/s], [rad/s]. deadband: axis magnitude ignored.
        q_start, clock: see :class:`EndEffectorLeader`.
    """

    @classmethod
    def usage(cls, options: dict[str, Any]) -> str:
        return "\n".join([
            "SpaceMouse: push / tilt the cap: move / turn the gripper (x away, y left, z up)",
            f"  {options.get('speed_mps', SPEED_MPS):g} m/s and {options.get('speed_rps', SPEED_RPS):g} rad/s at full deflection",
            "  the left button closes the gripper, the right one opens it",
        ])

    @classmethod
    def preflight(cls, options: dict[str, Any]) -> None:
        if options.get("device") is None:
            open_spacemouse().close()

    def __init__(self, robot: str = "ur5", device: Any = None, speed_mps: float = SPEED_MPS, speed_rps: float = SPEED_RPS,
                 deadband: float = 0.05, q_start: np.ndarray | None = None, clock: Clock | None = None) -> None:
        super().__init__(robot, SpaceMouseSource(device, speed_mps, speed_rps, deadband), q_start=q_start, clock=clock)
