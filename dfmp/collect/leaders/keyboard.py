"""Keyboard leader: keys typed in collect's terminal (local or over ``ssh -t``) nudge the TCP; mink IK follows.

Each key press moves the target one step (hold a key: the terminal's auto-repeat, ~30 presses/s, moves it on
at ~0.15 m/s with the default 5 mm step)::

    i / k   +x / -x        j / l   +y / -y        u / o   +z / -z          (step_m, robot base frame)
    t / g   +roll / -roll  y / h   +pitch / -pitch  r / f   +yaw / -yaw    (step_rad, about the TCP)
    space   toggle the gripper            c / v   close / open it

Either case. The episode keys (``n`` keep, ``d`` discard, ``q`` stop: :data:`dfmp.collect.keyboard.EPISODE_KEYS`)
are not bound (a test checks the tables never overlap). The leader reads no terminal itself: in ``dfmp collect``
the foreground process is the one reader of the terminal (:class:`dfmp.collect.keyboard.KeyReader`) and hands
the other keys to the leader node over the bus (``collect/keys``), which calls :meth:`KeyboardLeader.feed_keys`.
Elsewhere, feed it from a ``KeyReader(on_keys=leader.feed_keys)``.
"""

from __future__ import annotations

import threading
from typing import Any, ClassVar

import numpy as np

from dfmp.clock import Clock
from dfmp.collect.errors import LeaderError
from dfmp.collect.leaders.base import register_leader
from dfmp.collect.leaders.ee import EndEffectorLeader, Motion, MotionSource

# key -> (what, axis, sign): "move" [step_m], "turn" [step_rad] along / about the base axis; the gripper's keys
KEYMAP: dict[str, tuple[str, int, int]] = {
    "i": ("move", 0, 1), "k": ("move", 0, -1), "j": ("move", 1, 1), "l": ("move", 1, -1),
    "u": ("move", 2, 1), "o": ("move", 2, -1),
    "t": ("turn", 0, 1), "g": ("turn", 0, -1), "y": ("turn", 1, 1), "h": ("turn", 1, -1),
    "r": ("turn", 2, 1), "f": ("turn", 2, -1),
}
GRIPPER_KEYS: dict[str, float | str] = {" ": "toggle", "c": 1.0, "v": 0.0}
STEP_M, STEP_RAD = 0.005, 0.05
"""Default step of one key press [m], [rad]."""


def key_motion(key: str, step_m: float, step_rad: float) -> Motion | None:
    """The motion of one key (None: not bound)."""
    key = key.lower()
    if key in KEYMAP:
        what, axis, sign = KEYMAP[key]
        v = [0.0, 0.0, 0.0]
        v[axis] = sign * (step_m if what == "move" else step_rad)
        return Motion(translate=tuple(v)) if what == "move" else Motion(rotate=tuple(v))
    if key in GRIPPER_KEYS:
        return Motion(gripper=GRIPPER_KEYS[key])
    return None


def key_help(step_m: float, step_rad: float) -> str:
    """The key map, for the operator (printed once by ``dfmp collect --leader keyboard``), lines < 80 columns."""
    return "\n".join([
        "keyboard: a press moves the gripper one step (robot base frame); hold to repeat",
        f"  i/k +x/-x   j/l +y/-y   u/o +z/-z      {step_m * 1000:g} mm a press",
        f"  t/g roll    y/h pitch   r/f yaw  (+/-) {np.degrees(step_rad):.1f} deg a press",
        "  space toggles the gripper, c closes it, v opens it",
    ])


class KeyboardSource(MotionSource):
    """Key presses handed over by :meth:`feed` (any thread), turned into motions at each :meth:`poll`.

    Attributes: ``ignored``: keys fed that are not bound (counted, never an error).
    """

    def __init__(self, step_m: float = STEP_M, step_rad: float = STEP_RAD) -> None:
        if not (step_m > 0 and step_rad > 0):
            raise LeaderError(f"keyboard steps must be > 0, got step_m={step_m}, step_rad={step_rad}")
        self.step_m, self.step_rad = step_m, step_rad
        self.ignored = 0
        self._pending: list[Motion] = []
        self._lock = threading.Lock()

    def feed(self, keys: str) -> int:
        """Queue the motions of ``keys``; returns how many of them are bound."""
        motions = [key_motion(k, self.step_m, self.step_rad) for k in keys]
        bound = [m for m in motions if m is not None]
        with self._lock:
            self._pending += bound
            self.ignored += len(motions) - len(bound)
        return len(bound)

    def poll(self, now_ns: int) -> list[Motion]:
        with self._lock:
            out, self._pending = self._pending, []
        return out


@register_leader("keyboard")
class KeyboardLeader(EndEffectorLeader):
    """The TCP of ``robot`` driven from the keyboard (see the module docstring for the keys).

    Args:
        robot: robot spec name (one arm).
        step_m, step_rad: one key press [m], [rad]. q_start, clock: see :class:`EndEffectorLeader`.
    """

    terminal_keys: ClassVar[bool] = True

    @classmethod
    def usage(cls, options: dict[str, Any]) -> str:
        return key_help(options.get("step_m", STEP_M), options.get("step_rad", STEP_RAD))

    def __init__(self, robot: str = "ur5", step_m: float = STEP_M, step_rad: float = STEP_RAD,
                 q_start: np.ndarray | None = None, clock: Clock | None = None) -> None:
        super().__init__(robot, KeyboardSource(step_m, step_rad), q_start=q_start, clock=clock)

    def feed_keys(self, keys: str) -> int:
        return self.source.feed(keys)
