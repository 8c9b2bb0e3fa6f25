"""SpaceMouse leader: a 3Dconnexion SpaceMouse's 6 axes move the TCP at a speed; mink IK follows.

The device is read through ``pyspacemouse`` (optional extra ``dfmp[spacemouse]``; it needs the system's
hidapi library), opened with its ROS axis convention (x forward, y left, z up, like a robot's base frame);
its device's ``read()`` gives the latest ``SpaceMouseState`` (``t, x, y, z, roll, pitch, yaw, buttons``) with
axes in [-1, 1]. Each leader read turns the state into a motion over the time since the last one:
translation = axes · ``speed_mps`` · dt, rotation = axes · ``speed_rps`` · dt (axes below ``deadband`` count
as 0). Button 0 closes the gripper, button 1 opens it. ``axis_map`` maps device axes to the robot base
frame (default: device x, y, z, roll, pitch, yaw -> base x, y, z, roll, pitch, yaw).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dfmp.clock import NS_PER_S, Clock
from dfmp.collect.errors import LeaderError
from dfmp.collect.leaders.base import register_leader
from dfmp.collect.leaders.ee import EndEffectorLeader, Motion, MotionSource

AXES = ("x", "y", "z", "roll", "pitch", "yaw")


class SpaceMouseSource(MotionSource):
    """Motions from a pyspacemouse-style ``device`` (anything with ``read()`` returning such a state);
    None opens the first SpaceMouse through ``pyspacemouse`` on connect."""

    def __init__(self, device: Any = None, speed_mps: float = 0.10, speed_rps: float = 0.6, deadband: float = 0.05,
                 axis_map: tuple[tuple[int, float], ...] = tuple((i, 1.0) for i in range(6))) -> None:
        if not (speed_mps > 0 and speed_rps > 0 and 0 <= deadband < 1):
            raise LeaderError(f"spacemouse needs speeds > 0 and a deadband in [0, 1); got {speed_mps}, {speed_rps}, {deadband}")
        if len(axis_map) != 6:
            raise LeaderError(f"axis_map needs 6 (device axis, sign) pairs, got {len(axis_map)}")
        self.device = device
        self.speed = np.array([speed_mps] * 3 + [speed_rps] * 3)
        self.deadband = deadband
        self.axis_map = axis_map
        self._last_ns: int | None = None
        self._buttons: tuple[int, ...] = ()
        self._opened = False

    def connect(self) -> None:
        if self.device is None:
            try:
                import pyspacemouse
            except ImportError as exc:
                raise LeaderError(f"the spacemouse leader needs pyspacemouse (pip install 'dfmp[spacemouse]'): {exc}") from None
            conv = getattr(pyspacemouse, "AxisConvention", None)  # 2.x: ask for ROS axes (x forward, y left, z up)
            try:
                dev = pyspacemouse.open(axis_convention=conv.ROS) if conv is not None else pyspacemouse.open()
            except (RuntimeError, ValueError, OSError) as exc:
                raise LeaderError(f"no SpaceMouse could be opened: {exc}") from None
            if not dev:
                raise LeaderError("no SpaceMouse found (is it plugged in, and may this user read its hidraw device?)")
            self.device, self._opened = (dev if hasattr(dev, "read") else pyspacemouse), True

    def close(self) -> None:
        if self._opened:
            self.device.close()
            self._opened = False

    def poll(self, now_ns: int) -> list[Motion]:
        if self.device is None:
            raise LeaderError("spacemouse read before connect")
        state = self.device.read()
        dt = 0.0 if self._last_ns is None else max(0.0, (now_ns - self._last_ns) / NS_PER_S)
        self._last_ns = now_ns
        raw = np.array([float(getattr(state, a)) for a in AXES])
        if not np.all(np.isfinite(raw)):
            raise LeaderError(f"spacemouse gave non-finite axes {raw.tolist()}")
        raw = np.where(np.abs(raw) < self.deadband, 0.0, np.clip(raw, -1.0, 1.0))
        axes = np.array([sign * raw[i] for i, sign in self.axis_map])
        step = axes * self.speed * dt
        out = [Motion(translate=tuple(step[:3]), rotate=tuple(step[3:]))]
        buttons = tuple(int(b) for b in getattr(state, "buttons", ()))
        pressed = [i for i, b in enumerate(buttons) if b and (i >= len(self._buttons) or not self._buttons[i])]
        self._buttons = buttons
        if 0 in pressed:
            out.append(Motion(gripper=1.0))
        if 1 in pressed:
            out.append(Motion(gripper=0.0))
        return out


@register_leader("spacemouse")
class SpaceMouseLeader(EndEffectorLeader):
    """The TCP of ``robot`` driven by a SpaceMouse (see the module docstring).

    Args:
        robot: robot spec name (one arm). device: a pyspacemouse-style device (None: open one on connect).
        speed_mps, speed_rps: speed at full deflection [m/s], [rad/s]. deadband: axis magnitude ignored.
        q_start, clock: see :class:`EndEffectorLeader`.
    """

    def __init__(self, robot: str = "ur5", device: Any = None, speed_mps: float = 0.10, speed_rps: float = 0.6,
                 deadband: float = 0.05, q_start: np.ndarray | None = None, clock: Clock | None = None) -> None:
        super().__init__(robot, SpaceMouseSource(device, speed_mps, speed_rps, deadband), q_start=q_start, clock=clock)
