"""Gamepad leader: a Linux joystick device's sticks move the TCP at a speed; mink IK follows.

Read through the kernel's joystick API (``/dev/input/jsN``, ``linux/joystick.h``; no library): every event is
8 bytes, ``struct js_event {u32 time [ms]; s16 value; u8 type; u8 number}``; type 1 is a button (value 0 or 1),
type 2 an axis (value in [-32767, 32767]), with 0x80 or'ed in for the events the kernel sends on open with the
initial state. The device is opened non-blocking and each leader read takes every event that arrived; the
sticks then set the TCP's speed (:class:`~dfmp.collect.leaders.ee.DeflectionSource`). The default map fits an
Xbox-layout pad on Linux's xpad driver (axes 0/1 left stick, 3/4 right stick, 6/7 d-pad; a stick pushed up
reads negative)::

    left stick   up / down  +x / -x      left / right  +y / -y
    right stick  up / down  +z / -z      left / right  +yaw / -yaw
    d-pad        up / down  +pitch / -pitch   left / right  -roll / +roll
    A (button 0) closes the gripper, B (button 1) opens it

``dfmp collect --leader gamepad --port /dev/input/js1`` names another device (default ``/dev/input/js0``).
"""

from __future__ import annotations

import os
import struct
from typing import Any

import numpy as np

from dfmp.clock import Clock
from dfmp.collect.errors import LeaderError
from dfmp.collect.leaders.base import register_leader
from dfmp.collect.leaders.ee import SPEED_MPS, SPEED_RPS, AxisMap, DeflectionSource, EndEffectorLeader

JS_EVENT = struct.Struct("<IhBB")
"""``struct js_event``: time [ms], value, type, number."""
JS_BUTTON, JS_AXIS, JS_INIT = 0x01, 0x02, 0x80
AXIS_FULL = 32767.0
DEFAULT_DEVICE = "/dev/input/js0"
XPAD_MAP: AxisMap = ((1, -1.0), (0, -1.0), (4, -1.0), (6, 1.0), (7, -1.0), (3, -1.0))
"""Base x, y, z, roll, pitch, yaw from an Xbox-layout pad's axes (see the module docstring)."""


class Joystick:
    """A Linux joystick device, read without blocking: ``axes`` (m,) in [-1, 1] and ``buttons`` (0/1) now.

    Attributes: ``events``: events read; ``unknown``: events of another type (counted, ignored).
    """

    def __init__(self, path: str = DEFAULT_DEVICE) -> None:
        self.path = path
        self.fd: int | None = None
        self.axes = np.zeros(0)
        self.buttons: list[int] = []
        self.events = self.unknown = 0
        self._rest = b""

    def open(self) -> None:
        """Open the device; a :class:`LeaderError` says what to fix (none there, no permission)."""
        try:
            self.fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK)
        except FileNotFoundError:
            raise LeaderError(f"no gamepad at {self.path}: plug it in (`ls /dev/input/js*` lists the joysticks) "
                              "or name it with --port") from None
        except PermissionError:
            raise LeaderError(f"this user may not read {self.path}: add it to the input group "
                              "(sudo usermod -aG input $USER, then log in again)") from None
        except OSError as exc:
            raise LeaderError(f"cannot open the gamepad {self.path}: {exc}") from None

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def read(self) -> int:
        """Apply every event that arrived (up to 64 reads of 64 events); returns how many."""
        if self.fd is None:
            raise LeaderError(f"gamepad {self.path} read before open")
        n = 0
        for _ in range(64):
            try:
                data = os.read(self.fd, 64 * JS_EVENT.size)
            except BlockingIOError:  # nothing new
                break
            except OSError as exc:
                raise LeaderError(f"gamepad {self.path} read failed ({exc}): was it unplugged?") from None
            if not data:
                break
            buf = self._rest + data
            whole = len(buf) - len(buf) % JS_EVENT.size
            for _t_ms, value, kind, number in JS_EVENT.iter_unpack(buf[:whole]):
                self._apply(value, kind & ~JS_INIT, number)
                n += 1
            self._rest = buf[whole:]
        self.events += n
        return n

    def _apply(self, value: int, kind: int, number: int) -> None:
        if kind == JS_AXIS:
            if number >= self.axes.size:
                self.axes = np.concatenate([self.axes, np.zeros(number + 1 - self.axes.size)])
            self.axes[number] = value / AXIS_FULL
        elif kind == JS_BUTTON:
            self.buttons += [0] * (number + 1 - len(self.buttons))
            self.buttons[number] = int(value != 0)
        else:
            self.unknown += 1


class GamepadSource(DeflectionSource):
    """Motions from the joystick device at ``path`` (see the module docstring)."""

    def __init__(self, path: str = DEFAULT_DEVICE, speed_mps: float = SPEED_MPS, speed_rps: float = SPEED_RPS,
                 deadband: float = 0.15, axis_map: AxisMap = XPAD_MAP) -> None:
        super().__init__(axis_map, speed_mps, speed_rps, deadband, close_button=0, open_button=1)
        self.joystick = Joystick(path)

    def connect(self) -> None:
        self.joystick.open()

    def close(self) -> None:
        self.joystick.close()

    def latest(self) -> tuple[np.ndarray, tuple[int, ...]]:
        self.joystick.read()
        return self.joystick.axes.copy(), tuple(self.joystick.buttons)


@register_leader("gamepad")
class GamepadLeader(EndEffectorLeader):
    """The TCP of ``robot`` driven by a gamepad (see the module docstring).

    Args:
        robot: robot spec name (one arm). device: the joystick device. speed_mps, speed_rps: speed at full
        deflection [m/s], [rad/s]. deadband: stick magnitude ignored. axis_map: base axes from device axes.
        q_start, clock: see :class:`EndEffectorLeader`.
    """

    @classmethod
    def options(cls, robot: str, task: str, port: str) -> dict[str, Any]:
        return {"robot": robot, "device": port or DEFAULT_DEVICE}

    @classmethod
    def usage(cls, options: dict[str, Any]) -> str:
        return "\n".join([
            f"gamepad {options.get('device', DEFAULT_DEVICE)}: left stick x / y, right stick z / yaw, d-pad roll / pitch",
            f"  {options.get('speed_mps', SPEED_MPS):g} m/s and {options.get('speed_rps', SPEED_RPS):g} rad/s at full "
            "deflection; A closes the gripper, B opens it",
        ])

    @classmethod
    def preflight(cls, options: dict[str, Any]) -> None:
        js = Joystick(options.get("device", DEFAULT_DEVICE))
        js.open()
        js.close()

    def __init__(self, robot: str = "ur5", device: str = DEFAULT_DEVICE, speed_mps: float = SPEED_MPS,
                 speed_rps: float = SPEED_RPS, deadband: float = 0.15, axis_map: AxisMap = XPAD_MAP,
                 q_start: np.ndarray | None = None, clock: Clock | None = None) -> None:
        super().__init__(robot, GamepadSource(device, speed_mps, speed_rps, deadband, axis_map), q_start=q_start, clock=clock)
