"""Recorded SpaceMouse input at the HID read boundary, for the collect tests (not a test module).

``fake_hid/easyhid.py`` stands in for the HID layer pyspacemouse reads through; :class:`HidRecording` lists the
devices plugged in and appends the HID reports a SpaceNavigator (046d:c626) sends, as a test goes.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

FAKE_HID_DIR = Path(__file__).parent / "fake_hid"
SCALE = 350.0  # pyspacemouse's axis scale: a raw value of 350 reads as full deflection (1.0)


class HidRecording:
    """The HID devices a test plugs in (``DFMP_FAKE_HID``) and their report files."""

    def __init__(self, folder: Path, deny: bool = False, devices: int = 1) -> None:
        self.listing = folder / "hid_devices.json"
        self.paths = [folder / f"hidraw{i}" for i in range(devices)]
        for p in self.paths:
            p.write_bytes(b"")
        self.listing.write_text(json.dumps([{"path": str(p), "vendor_id": 0x46D, "product_id": 0xC626,
                                             "product": "SpaceNavigator", "deny": deny} for p in self.paths]))

    def send(self, *reports: bytes) -> None:
        """Append reports to the first device, as it would send them."""
        with open(self.paths[0], "a") as f:
            f.write("".join(r.hex() + "\n" for r in reports))

    @staticmethod
    def push(left: float = 0.0, away: float = 0.0, up: float = 0.0) -> bytes:
        """The translation report of the cap pushed left / away from the operator / up (each in [-1, 1]);
        raw HID axes: +x right, +y toward the operator, +z down."""
        return bytes([1]) + struct.pack("<hhh", round(-left * SCALE), round(-away * SCALE), round(-up * SCALE))

    @staticmethod
    def buttons(left: bool = False, right: bool = False) -> bytes:
        return bytes([3, int(left) | int(right) << 1])


def use_fake_hid(monkeypatch, recording: HidRecording) -> None:
    """Point pyspacemouse at the fake HID layer, in this process and in the nodes it spawns (sys.path travels)."""
    monkeypatch.setenv("DFMP_FAKE_HID", str(recording.listing))
    monkeypatch.syspath_prepend(str(FAKE_HID_DIR))
    for name in [m for m in sys.modules if m == "easyhid" or m.startswith(("easyhid.", "pyspacemouse"))]:
        monkeypatch.delitem(sys.modules, name)  # re-imported from the fake; restored after the test
