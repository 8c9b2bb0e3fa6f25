"""A stand-in for ``easyhid`` — the HID layer pyspacemouse reads through — whose devices replay recorded HID reports.

Put this folder first on ``sys.path`` (a spawned node inherits it) and ``pyspacemouse`` runs unchanged on top of
it: its device discovery, report decoding, axis convention and buttons are the real ones; only the HID read is
replaced. ``DFMP_FAKE_HID`` names a JSON file listing the devices plugged in::

    [{"path": "/tmp/x/hidraw0", "vendor_id": 1133, "product_id": 50726, "product": "SpaceNavigator", "deny": false}]

Each device's ``path`` is a file of recorded HID reports, one hex line each, which a test appends to as it goes:
``read()`` returns the next whole line as bytes (one report, as a hidraw read does) or an empty bytearray when no
new one has arrived (a non-blocking read). ``"deny": true`` makes ``open()`` fail as hidapi does for a device this
user may not read; a device whose file is removed fails its reads as an unplugged one does.
"""

from __future__ import annotations

import json
import os


class HIDException(Exception):
    pass


class HIDDevice:
    def __init__(self, entry: dict) -> None:
        self.path = entry["path"]
        self.vendor_id, self.product_id = int(entry["vendor_id"]), int(entry["product_id"])
        self.product_string, self.manufacturer_string = entry.get("product", ""), "3Dconnexion"
        self.release_number, self.serial_number = 0x0100, ""
        self.usage_page, self.usage, self.interface_number = 1, 8, 0
        self._deny = bool(entry.get("deny", False))
        self._offset = 0
        self._is_open = False
        self.nonblocking = False

    def open(self) -> None:
        if self._deny or self._is_open:
            raise HIDException("Failed to open device")
        self._is_open = True

    def close(self) -> None:
        self._is_open = False

    def set_nonblocking(self, enable: bool) -> None:
        self.nonblocking = bool(enable)

    def read(self, size: int = 64, timeout: int | None = None) -> bytearray:
        if not self._is_open:
            raise HIDException("HIDDevice not open")
        if not os.path.exists(self.path):  # unplugged
            raise HIDException("Failed to read from HID device: -1")
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            line = f.readline()
        if not line.endswith(b"\n"):  # nothing new (or a line still being written)
            return bytearray()
        self._offset += len(line)
        return bytearray(bytes.fromhex(line.decode()))[:size]

    def write(self, data: bytes, report_id: int = 0) -> int:
        return len(data) + 1


class Enumeration:
    def __init__(self, vid: int = 0, pid: int = 0) -> None:
        listing = os.environ.get("DFMP_FAKE_HID", "")
        entries = json.loads(open(listing).read()) if listing else []
        self.device_list = [HIDDevice(e) for e in entries
                            if vid in (0, e["vendor_id"]) and pid in (0, e["product_id"])]

    def find(self, vid=None, pid=None, path=None, **_filters) -> list[HIDDevice]:
        return [d for d in self.device_list
                if vid in (0, None, d.vendor_id) and pid in (0, None, d.product_id) and path in (None, d.path)]
