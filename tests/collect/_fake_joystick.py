"""A Linux joystick device emulated by a file, for the collect tests (not a test module).

The gamepad leader reads ``/dev/input/jsN`` with plain ``os.read``; this file takes its place: the test
appends ``struct js_event`` records (the kernel's joystick API) as the pad would send them.
"""

from __future__ import annotations

import struct
from pathlib import Path

JS_EVENT = struct.Struct("<IhBB")  # time [ms], value, type, number: written independently of the leader's copy


class JoystickRecording:
    """An Xbox-layout pad (8 axes, 11 buttons) at ``path``; the kernel's initial-state events come first."""

    def __init__(self, path: Path) -> None:
        self.path, self.t_ms = path, 0
        path.write_bytes(b"".join(JS_EVENT.pack(0, 0, 0x82, i) for i in range(8))
                         + b"".join(JS_EVENT.pack(0, 0, 0x81, i) for i in range(11)))

    def send(self, *events: tuple[int, int, int]) -> None:
        """Append events ``(type, number, value)``: type 1 a button, 2 an axis (value in [-32767, 32767])."""
        self.t_ms += 10
        with open(self.path, "ab") as f:
            f.write(b"".join(JS_EVENT.pack(self.t_ms, value, kind, number) for kind, number, value in events))

    @staticmethod
    def stick(number: int, deflection: float) -> tuple[int, int, int]:
        return (2, number, round(deflection * 32767))

    @staticmethod
    def button(number: int, pressed: bool) -> tuple[int, int, int]:
        return (1, number, int(pressed))
