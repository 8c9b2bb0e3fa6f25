"""Gello leader: a passive replica arm of Dynamixel servos read over protocol 2.0.

One read = one group sync read of Present Position (address 132, 4 bytes, signed) from every
joint servo and the gripper servo, through ``dynamixel-sdk`` (imported on :meth:`connect`, as
it is an optional dependency). Joints map as ``q = (ticks·π/2048 − offset)·sign`` [rad]; the
gripper linearly from its open/closed readings to [0, 1]. See :mod:`dfmp.collect.leaders.gello_config`.
"""

from __future__ import annotations

import numpy as np

from dfmp.clock import Clock, WallClock
from dfmp.collect.errors import LeaderError
from dfmp.collect.leaders.base import Leader, LeaderReading, register_leader
from dfmp.collect.leaders.gello_config import (
    Calibration,
    GelloConfig,
    GripperConfig,
    calibrate_offsets,
    ticks_to_rad,
)

ADDR_TORQUE_ENABLE = 64
ADDR_PRESENT_POSITION = 132
LEN_PRESENT_POSITION = 4
PING_TRIES = 5


def _sdk():
    try:
        import dynamixel_sdk
    except ImportError:
        raise LeaderError("the gello leader needs dynamixel-sdk: pip install 'dfmp[gello]'") from None
    return dynamixel_sdk


@register_leader("gello")
class GelloLeader(Leader):
    """A Gello arm on a serial port.

    Args:
        config: a :class:`GelloConfig`, or a robot name to :meth:`GelloConfig.load`.
        port: serial device (``/dev/ttyUSB0``) or an emulator's pty path.
        baud: overrides ``config.baud`` [bit/s].
        clock: stamps readings.
    """

    def __init__(self, config: GelloConfig | str, port: str, baud: int | None = None, clock: Clock | None = None) -> None:
        self.config = GelloConfig.load(config) if isinstance(config, str) else config
        self.port = port
        self.baud = int(baud if baud is not None else self.config.baud)
        self.clock = clock or WallClock()
        self.n_joints = self.config.n_joints
        self.n_grippers = 1 if self.config.gripper else 0
        self._port = None
        self._sync = None
        self.reads = 0
        self.errors = 0
        self.rejected = 0

    needs_port = True

    @classmethod
    def options(cls, robot: str, task: str, port: str) -> dict:
        return {"config": robot, "port": port}

    @classmethod
    def calibration_json(cls, robot: str) -> str:
        return GelloConfig.load(robot).to_json()

    def connect(self) -> None:
        """Open the port, ping every servo, disable torque (the arm is moved by hand)."""
        sdk = _sdk()
        port = sdk.PortHandler(self.port)
        try:
            opened = port.openPort()
        except Exception as e:  # pyserial raises SerialException / OSError
            raise LeaderError(f"cannot open serial port {self.port!r}: {e}") from None
        if not opened:
            raise LeaderError(f"cannot open serial port {self.port!r}")
        if not port.setBaudRate(self.baud):
            port.closePort()
            raise LeaderError(f"serial port {self.port!r} refuses baud rate {self.baud}")
        ph = sdk.PacketHandler(2.0)
        missing = []
        for i in self.config.all_ids:
            for _ in range(PING_TRIES):  # a late status packet (a busy host, a noisy bus) is not a missing servo
                _, result, _ = ph.ping(port, i)
                if result == sdk.COMM_SUCCESS:
                    break
            else:
                missing.append(i)
        if missing:
            port.closePort()
            raise LeaderError(f"no answer from Dynamixel id(s) {missing} on {self.port} at {self.baud} baud")
        for i in self.config.all_ids:
            ph.write1ByteTxRx(port, i, ADDR_TORQUE_ENABLE, 0)
        sync = sdk.GroupSyncRead(port, ph, ADDR_PRESENT_POSITION, LEN_PRESENT_POSITION)
        for i in self.config.all_ids:
            if not sync.addParam(i):
                port.closePort()
                raise LeaderError(f"cannot add Dynamixel id {i} to the sync read")
        self._sdk, self._port, self._ph, self._sync = sdk, port, ph, sync

    def close(self) -> None:
        if self._port is not None:
            self._port.closePort()
            self._port = None

    def read_ticks(self) -> np.ndarray:
        """Present position of every servo (joints, then gripper) [ticks] as int64 (n [+1],)."""
        if self._sync is None:
            raise LeaderError("GelloLeader.read before connect()")
        result = self._sync.txRxPacket()
        if result != self._sdk.COMM_SUCCESS:
            self.errors += 1
            raise LeaderError(f"sync read failed on {self.port}: {self._silent_ids()} "
                              f"({self._ph.getTxRxResult(result).strip()})")
        out = np.empty(len(self.config.all_ids), dtype=np.int64)
        for k, i in enumerate(self.config.all_ids):
            if not self._sync.isAvailable(i, ADDR_PRESENT_POSITION, LEN_PRESENT_POSITION):
                self.errors += 1
                raise LeaderError(f"no present position from Dynamixel id {i} on {self.port}")
            v = self._sync.getData(i, ADDR_PRESENT_POSITION, LEN_PRESENT_POSITION)
            out[k] = v - (1 << 32) if v >= 1 << 31 else v  # signed 32-bit
        self.reads += 1
        return out

    def _silent_ids(self) -> str:
        """After a failed sync read: which servos do not answer a ping (the SDK stops at the first gap)."""
        silent = []
        for i in self.config.all_ids:
            if self._sync.isAvailable(i, ADDR_PRESENT_POSITION, LEN_PRESENT_POSITION):
                continue
            _, result, _ = self._ph.ping(self._port, i)
            if result != self._sdk.COMM_SUCCESS:
                silent.append(i)
        return f"no answer from Dynamixel id(s) {silent}" if silent else "every servo answers a ping now"

    def read(self) -> LeaderReading:
        """One reading; a failed bus read or a non-finite result raises :class:`LeaderError` and is
        counted (``errors`` / ``rejected``), so the caller skips the cycle and keeps going."""
        ticks = self.read_ticks()
        stamp = self.clock.now_ns()
        n = self.n_joints
        q = self.config.joints_rad(ticks[:n])
        g = np.array([self.config.gripper.closure(int(ticks[n]))]) if self.config.gripper else np.zeros(0)
        try:
            return LeaderReading(stamp, q, g)
        except LeaderError as e:
            self.rejected += 1
            raise LeaderError(f"gello on {self.port}: ticks {ticks.tolist()} gave a reading that is not finite ({e})") from None


def calibrate_gello(leader: GelloLeader, pose_rad: np.ndarray | None = None, samples: int = 10) -> tuple[GelloConfig, Calibration]:
    """Find a connected Gello's offsets with the arm held in ``pose_rad`` (default: the config's).

    Averages ``samples`` reads. Returns the config with new offsets (not saved) and the fit.
    """
    cfg = leader.config
    pose = np.asarray(cfg.calibration_pose_rad if pose_rad is None else pose_rad, dtype=np.float64)
    ticks = np.mean([leader.read_ticks()[: cfg.n_joints] for _ in range(max(1, samples))], axis=0)
    cal = calibrate_offsets(ticks_to_rad(ticks), pose, np.asarray(cfg.signs))
    return cfg.with_offsets(cal.offsets_rad).calibrated(cal), cal


def gripper_from_readings(gripper_id: int, open_ticks: int, closed_ticks: int) -> GripperConfig:
    """A :class:`GripperConfig` from two readings of the trigger (open, then closed)."""
    return GripperConfig(int(gripper_id), int(open_ticks), int(closed_ticks))


__all__ = ["GelloConfig", "GelloLeader", "calibrate_gello", "gripper_from_readings"]
