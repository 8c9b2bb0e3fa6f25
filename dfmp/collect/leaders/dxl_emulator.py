"""An emulator of Dynamixel servos speaking protocol 2.0 on a pseudo-terminal.

The real ``dynamixel-sdk`` opens the pty's slave path like a U2D2 serial adapter, so tests and
benchmarks exercise the driver's whole code path (framing, CRC, sync read) with no hardware.

Protocol 2.0 framing (ROBOTIS e-manual, "Protocol 2.0")::

    instruction: FF FF FD 00 | id | len_lo len_hi | inst | params... | crc_lo crc_hi
    status:      FF FF FD 00 | id | len_lo len_hi | 0x55 | err | params... | crc_lo crc_hi

``len`` counts the bytes after itself (instruction/status byte, error, params, CRC).
Between the length field and the CRC, every ``FF FF FD`` is byte-stuffed to ``FF FF FD FD``; the
CRC (CRC-16, polynomial 0x8005, initial value 0, not reflected) covers the stuffed packet from
the first header byte to the byte before the CRC.

Served instructions: PING, READ, WRITE, SYNC READ, SYNC WRITE. Unknown instructions answer with
error 0x02, a bad CRC with error 0x03. Broadcast (id 0xFE) ping answers from every servo; sync
read answers one status packet per listed id, in order, from the servos that exist.
"""

from __future__ import annotations

import os
import select
import struct
import threading
import time
import tty
from dataclasses import dataclass
from typing import Any

from dfmp.collect.errors import LeaderError

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
INST_PING, INST_READ, INST_WRITE = 0x01, 0x02, 0x03
INST_SYNC_READ, INST_SYNC_WRITE, INST_STATUS = 0x82, 0x83, 0x55
ERR_INSTRUCTION, ERR_CRC, ERR_DATA_LENGTH, ERR_ACCESS = 0x02, 0x03, 0x05, 0x07
ADDR_MODEL_NUMBER, ADDR_FIRMWARE, ADDR_ID, ADDR_TORQUE_ENABLE = 0, 6, 7, 64
ADDR_PRESENT_POSITION = 132
CONTROL_TABLE_SIZE = 1024
MODEL_XL330_M288 = 1200


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
        table.append(crc)
    return tuple(table)


_TABLE = _crc_table()


def crc16(data: bytes | bytearray, crc: int = 0) -> int:
    """CRC-16 of protocol 2.0 (poly 0x8005, init 0, MSB first) over ``data``."""
    for b in data:
        crc = ((crc << 8) ^ _TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert an ``FD`` after every ``FF FF FD`` in ``body`` (instruction byte through params)."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            # avoid re-stuffing the FD we just inserted: only real data bytes reach here
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Undo :func:`stuff`: drop the ``FD`` that follows every ``FF FF FD``."""
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if body[i] == 0xFD and i >= 2 and body[i - 2] == 0xFF and body[i - 1] == 0xFF and i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1
        i += 1
    return bytes(out)


def build_packet(dxl_id: int, inst: int, params: bytes = b"", error: int | None = None) -> bytes:
    """Frame one packet; ``error`` set makes it a status packet (``inst`` must be 0x55)."""
    body = bytes([inst]) + (bytes([error]) if error is not None else b"") + params
    body = stuff(body)
    head = HEADER + bytes([dxl_id]) + struct.pack("<H", len(body) + 2)
    pkt = head + body
    return pkt + struct.pack("<H", crc16(pkt))


@dataclass
class ServoState:
    """One emulated servo: its id and 1 KiB control table (little-endian fields)."""

    dxl_id: int
    table: bytearray

    @classmethod
    def new(cls, dxl_id: int, ticks: int = 2048, model: int = MODEL_XL330_M288) -> ServoState:
        t = bytearray(CONTROL_TABLE_SIZE)
        struct.pack_into("<H", t, ADDR_MODEL_NUMBER, model)
        t[ADDR_FIRMWARE] = 52
        t[ADDR_ID] = dxl_id
        struct.pack_into("<i", t, ADDR_PRESENT_POSITION, ticks)
        return cls(dxl_id, t)


class DynamixelEmulator:
    """Servos on a pseudo-terminal: open :attr:`port` with ``dynamixel_sdk.PortHandler``.

    Args:
        positions: servo id -> present position [ticks] (4096 per turn, signed 32-bit).
        baud: emulated bus rate [bit/s]; with ``emulate_timing`` each byte costs 10/baud seconds
            on the wire (request and answer), as on a real half-duplex bus.
        emulate_timing: before answering, sleep the wire time of the request and the answers
            (one sleep per request; answers without a reply cost nothing).
        return_delay_s: extra delay before each status packet [s] (the servo's Return Delay Time).
    """

    def __init__(
        self,
        positions: dict[int, int],
        baud: int = 1_000_000,
        emulate_timing: bool = False,
        return_delay_s: float = 0.0,
    ) -> None:
        if not positions:
            raise LeaderError("DynamixelEmulator needs at least one servo id, got none")
        bad = [i for i in positions if not 0 <= i < BROADCAST_ID]
        if bad:
            raise LeaderError(f"servo ids must be in [0, 253], got {bad}")
        if baud <= 0:
            raise LeaderError(f"baud must be > 0, got {baud}")
        self.servos = {i: ServoState.new(i, t) for i, t in positions.items()}
        self.baud = baud
        self.emulate_timing = emulate_timing
        self.return_delay_s = return_delay_s
        self.packets = 0
        self.crc_errors = 0
        self._lock = threading.Lock()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="dxl-emulator", daemon=True)
        self._buf = bytearray()

    # ------------------------------------------------------------------ control
    def start(self) -> DynamixelEmulator:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> DynamixelEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def set_position(self, dxl_id: int, ticks: int) -> None:
        """Move servo ``dxl_id`` to ``ticks`` (what the next read returns)."""
        with self._lock:
            struct.pack_into("<i", self.servos[dxl_id].table, ADDR_PRESENT_POSITION, int(ticks))

    def set_positions(self, positions: dict[int, int]) -> None:
        for i, t in positions.items():
            self.set_position(i, t)

    def unplug(self, dxl_id: int) -> None:
        """Servo ``dxl_id`` stops answering (a cable pulled after connect)."""
        with self._lock:
            del self.servos[dxl_id]

    def read_u8(self, dxl_id: int, addr: int) -> int:
        return self.servos[dxl_id].table[addr]

    # ------------------------------------------------------------------ serving
    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            self._buf += data
            for pkt in self._packets():
                reply = self._handle(pkt)
                if reply:
                    self._send(reply, len(pkt))

    def _packets(self) -> list[bytes]:
        out = []
        while True:
            k = self._buf.find(HEADER)
            if k < 0:
                del self._buf[: max(0, len(self._buf) - 3)]
                return out
            del self._buf[:k]
            if len(self._buf) < 7:
                return out
            (length,) = struct.unpack_from("<H", self._buf, 5)
            total = 7 + length
            if len(self._buf) < total:
                return out
            out.append(bytes(self._buf[:total]))
            del self._buf[:total]

    def _send(self, packets: list[bytes], request_bytes: int = 0) -> None:
        """Write the answers after the wire time of the request and of the answers (one sleep)."""
        delay = len(packets) * self.return_delay_s
        if self.emulate_timing:
            delay += (request_bytes + sum(len(p) for p in packets)) * 10 / self.baud
        if delay > 0:
            time.sleep(delay)
        os.write(self._master, b"".join(packets))

    def _status(self, dxl_id: int, params: bytes = b"", error: int = 0) -> bytes:
        return build_packet(dxl_id, INST_STATUS, params, error=error)

    def _handle(self, pkt: bytes) -> list[bytes]:
        self.packets += 1
        dxl_id = pkt[4]
        (crc,) = struct.unpack_from("<H", pkt, len(pkt) - 2)
        if crc16(pkt[:-2]) != crc:
            self.crc_errors += 1
            return [self._status(dxl_id, error=ERR_CRC)] if dxl_id in self.servos else []
        body = unstuff(pkt[7:-2])
        inst, params = body[0], body[1:]
        with self._lock:
            if inst == INST_PING:
                ids = sorted(self.servos) if dxl_id == BROADCAST_ID else [dxl_id] if dxl_id in self.servos else []
                return [self._status(i, bytes(self.servos[i].table[0:2]) + bytes([self.servos[i].table[ADDR_FIRMWARE]])) for i in ids]
            if inst == INST_READ and dxl_id in self.servos:
                if len(params) != 4:
                    return [self._status(dxl_id, error=ERR_DATA_LENGTH)]
                addr, n = struct.unpack("<HH", params)
                if addr + n > CONTROL_TABLE_SIZE:
                    return [self._status(dxl_id, error=ERR_ACCESS)]
                return [self._status(dxl_id, bytes(self.servos[dxl_id].table[addr : addr + n]))]
            if inst == INST_WRITE:
                if len(params) < 2:
                    return [self._status(dxl_id, error=ERR_DATA_LENGTH)] if dxl_id in self.servos else []
                (addr,) = struct.unpack_from("<H", params)
                data = params[2:]
                targets = list(self.servos) if dxl_id == BROADCAST_ID else [dxl_id] if dxl_id in self.servos else []
                if addr + len(data) > CONTROL_TABLE_SIZE:
                    return [self._status(dxl_id, error=ERR_ACCESS)] if dxl_id in self.servos else []
                for i in targets:
                    self.servos[i].table[addr : addr + len(data)] = data
                return [self._status(dxl_id)] if dxl_id in self.servos else []
            if inst == INST_SYNC_READ:
                addr, n = struct.unpack_from("<HH", params)
                return [self._status(i, bytes(self.servos[i].table[addr : addr + n])) for i in params[4:] if i in self.servos]
            if inst == INST_SYNC_WRITE:
                addr, n = struct.unpack_from("<HH", params)
                rest = params[4:]
                for k in range(0, len(rest) - n, n + 1):
                    i = rest[k]
                    if i in self.servos:
                        self.servos[i].table[addr : addr + n] = rest[k + 1 : k + 1 + n]
                return []
            return [self._status(dxl_id, error=ERR_INSTRUCTION)] if dxl_id in self.servos else []


def _emulator_main(positions: dict[int, int], baud: int, emulate_timing: bool, conn) -> None:
    with DynamixelEmulator(positions, baud=baud, emulate_timing=emulate_timing) as emu:
        conn.send(emu.port)
        conn.recv()  # block until the parent says stop (or dies: EOFError)


class EmulatorProcess:
    """A :class:`DynamixelEmulator` in its own (spawned) process, like real servos on their own bus.

    In one process, the SDK's polling read loop and the emulator thread share the GIL, which adds
    milliseconds of jitter that real hardware does not have; benchmarks use this class.
    """

    def __init__(self, positions: dict[int, int], baud: int = 1_000_000, emulate_timing: bool = True) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_emulator_main, args=(positions, baud, emulate_timing, child), daemon=True)
        self._proc.start()
        if not self._conn.poll(30.0):
            self._proc.kill()
            raise LeaderError("Dynamixel emulator process did not start within 30 s")
        self.port: str = self._conn.recv()

    def stop(self) -> None:
        try:
            self._conn.send("stop")
        except (BrokenPipeError, OSError):
            pass
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def gello_pose_ticks(config: Any, q_rad: Any) -> dict[int, int]:
    """Servo readings [ticks] by id that make a Gello with ``config`` (a ``GelloConfig``) read joints
    ``q_rad`` (n,) [rad], gripper open: the inverse of ``GelloConfig.joints_rad``."""
    import numpy as np

    from dfmp.collect.leaders.gello_config import TICKS_PER_PI

    q = np.asarray(q_rad, dtype=np.float64)
    raw = q * np.asarray(config.signs) + np.asarray(config.offsets_rad)
    ticks = {i: int(round(r * TICKS_PER_PI / np.pi)) for i, r in zip(config.ids, raw, strict=True)}
    if config.gripper is not None:
        ticks[config.gripper.id] = config.gripper.open_ticks
    return ticks


class EmulatedGellos:
    """One :class:`EmulatorProcess` per arm's Gello: ``.port`` is ``"left=/dev/pts/3,right=/dev/pts/4"`` for a
    robot of several arms (what ``--port`` takes), the single pty for a one-arm robot.

    Args:
        buses: per arm key ("" for a one-arm robot), the servo readings [ticks] by id of that Gello.
        baud: emulated bus rate [bit/s].
        emulate_timing: sleep each request's and answer's wire time (as a real half-duplex bus).
    """

    def __init__(self, buses: dict[str, dict[int, int]], baud: int = 1_000_000, emulate_timing: bool = False) -> None:
        self.emulators: dict[str, EmulatorProcess] = {}
        try:
            for arm, positions in buses.items():
                self.emulators[arm] = EmulatorProcess(positions, baud=baud, emulate_timing=emulate_timing)
        except BaseException:
            self.stop()
            raise
        self.port = ",".join(f"{a}={e.port}" if a else e.port for a, e in self.emulators.items())

    def stop(self) -> None:
        for e in self.emulators.values():
            e.stop()

    def __enter__(self) -> EmulatedGellos:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def emulated_gello(robot: str, emulate_timing: bool = False) -> EmulatedGellos:
    """``dfmp collect --leader gello --emulate``: the robot's Gello (one per arm, each with its saved or shipped
    config) emulated on pseudo-terminals, held still at the follower's home pose, so the whole live pipeline
    (leader node, dynamixel-sdk, teleop, robot, recorder) runs with no hardware. Use as a context manager;
    ``.port`` is what to pass as ``--port``. No wire time is emulated unless ``emulate_timing``."""
    from dfmp.collect.leaders.gello import arm_configs
    from dfmp.robots.spec import get_robot_spec

    spec = get_robot_spec(robot)
    configs = arm_configs(robot)
    buses = {c.arm: gello_pose_ticks(c, spec.q_home[sl]) for c, sl in zip(configs, spec.joint_slices(), strict=True)}
    return EmulatedGellos(buses, baud=configs[0].baud, emulate_timing=emulate_timing)
