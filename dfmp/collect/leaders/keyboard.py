"""Keyboard leader: keys typed in a terminal (local or over SSH) nudge the TCP; mink IK follows.

Each key press moves the target one step (hold a key: the terminal's auto-repeat moves it on)::

    i / k   +x / -x        j / l   +y / -y        u / o   +z / -z          (step_m, robot base frame)
    t / g   +roll / -roll  y / h   +pitch / -pitch  r / f   +yaw / -yaw    (step_rad, about the TCP)
    space   toggle the gripper            c / v   close / open it

The keys collect uses for episodes (``n`` keep, ``d`` discard, ``q`` stop) are not bound. The terminal is
put in cbreak mode (no Enter needed, no echo) while connected and restored on close; anything that is not
a terminal (a pipe, a file: how tests feed recorded key presses) is read as is, without blocking.
"""

from __future__ import annotations

import os
import select
import sys
from typing import Any

import numpy as np

from dfmp.clock import Clock
from dfmp.collect.errors import LeaderError
from dfmp.collect.leaders.base import register_leader
from dfmp.collect.leaders.ee import EndEffectorLeader, Motion, MotionSource

_AXES = {"i": (0, 1), "k": (0, -1), "j": (1, 1), "l": (1, -1), "u": (2, 1), "o": (2, -1)}
_ROT = {"t": (0, 1), "g": (0, -1), "y": (1, 1), "h": (1, -1), "r": (2, 1), "f": (2, -1)}
_GRIP = {" ": "toggle", "c": 1.0, "v": 0.0}


def key_motion(key: str, step_m: float, step_rad: float) -> Motion | None:
    """The motion of one key (None: not bound)."""
    key = key.lower()
    if key in _AXES:
        axis, sign = _AXES[key]
        v = np.zeros(3)
        v[axis] = sign * step_m
        return Motion(translate=tuple(v))
    if key in _ROT:
        axis, sign = _ROT[key]
        v = np.zeros(3)
        v[axis] = sign * step_rad
        return Motion(rotate=tuple(v))
    if key in _GRIP:
        return Motion(gripper=_GRIP[key])
    return None


class KeyboardSource(MotionSource):
    """Key presses from a file descriptor (default: standard input), read without blocking.

    Attributes: ``ignored``: bytes read that are not bound keys (counted, never an error).
    """

    def __init__(self, fd: int | None = None, step_m: float = 0.005, step_rad: float = 0.05) -> None:
        if not (step_m > 0 and step_rad > 0):
            raise LeaderError(f"keyboard steps must be > 0, got step_m={step_m}, step_rad={step_rad}")
        self.fd = sys.stdin.fileno() if fd is None else fd
        self.step_m, self.step_rad = step_m, step_rad
        self.ignored = 0
        self._saved: Any = None

    def connect(self) -> None:
        if os.isatty(self.fd):
            import termios
            import tty

            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)

    def close(self) -> None:
        if self._saved is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None

    def poll(self, now_ns: int) -> list[Motion]:
        out: list[Motion] = []
        while select.select([self.fd], [], [], 0)[0]:
            data = os.read(self.fd, 256)
            if not data:  # end of file: no more keys
                break
            for ch in data.decode("utf-8", errors="replace"):
                m = key_motion(ch, self.step_m, self.step_rad)
                if m is None:
                    self.ignored += 1
                else:
                    out.append(m)
        return out


@register_leader("keyboard")
class KeyboardLeader(EndEffectorLeader):
    """The TCP of ``robot`` driven from the keyboard (see the module docstring for the keys).

    Args:
        robot: robot spec name (one arm). fd: where keys come from (default standard input).
        step_m, step_rad: one key press [m], [rad]. q_start, clock: see :class:`EndEffectorLeader`.
    """

    def __init__(self, robot: str = "ur5", fd: int | None = None, step_m: float = 0.005, step_rad: float = 0.05,
                 q_start: np.ndarray | None = None, clock: Clock | None = None) -> None:
        super().__init__(robot, KeyboardSource(fd, step_m, step_rad), q_start=q_start, clock=clock)
