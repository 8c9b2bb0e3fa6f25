"""Gello leader: a passive replica arm of Dynamixel servos read over protocol 2.0, one bus per arm.

A robot of several arms is led by one Gello per arm (LeRobot's ``bi_so_leader`` pattern): each on its
own serial port with its own calibration file (:class:`GelloBus`), read together as one leader whose
joints and grippers concatenate in arm order (``dfmp collect --robot panda_bimanual --leader gello
--port left=/dev/ttyUSB0 --port right=/dev/ttyUSB1``; ``dfmp calibrate gello --robot panda_bimanual
--arm left --port /dev/ttyUSB0``).

One read of a bus = one group sync read of Present Position (address 132, 4 bytes, signed) from every
joint servo and the gripper servo, through ``dynamixel-sdk`` (imported on :meth:`connect`, as
it is an optional dependency). Joints map as ``q = (ticks·π/2048 − offset)·sign`` [rad]; the
gripper linearly from its open/closed readings to [0, 1]. See :mod:`dfmp.collect.leaders.gello_config`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor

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
READ_WAIT_S = 0.002
"""Blocking wait of one serial read [s]. dynamixel-sdk opens the port non-blocking (pyserial ``timeout=0``),
so its receive loop polls without pause and a reader takes a whole CPU core while an answer is on the
wire (measured: the bimanual leader node at 100 % of a core). With a short blocking read the thread sleeps
until the bytes it asked for are there; the SDK's own packet timeout still ends a read that gets no answer,
at most this much later."""


def _sdk():
    try:
        import dynamixel_sdk
    except ImportError:
        raise LeaderError("the gello leader needs dynamixel-sdk: pip install 'dfmp[gello]'") from None
    return dynamixel_sdk


class GelloBus:
    """One Gello arm on one serial port: connect, one group sync read per :meth:`read_ticks`, close.

    Args:
        config: the arm's :class:`GelloConfig`.
        port: serial device (``/dev/ttyUSB0``) or an emulator's pty path.
        baud: overrides ``config.baud`` [bit/s].
    """

    def __init__(self, config: GelloConfig, port: str, baud: int | None = None) -> None:
        self.config = config
        self.port = port
        self.baud = int(baud if baud is not None else config.baud)
        self._port = None
        self._sync = None
        self.reads = 0
        self.errors = 0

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
        port.ser.timeout = READ_WAIT_S  # the SDK's receive loop waits for bytes instead of polling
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
            self._sync = None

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

    def joints_and_gripper(self, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions (n,) [rad] and gripper closure (0 or 1 entries) in [0, 1] from one read's ticks."""
        n = self.config.n_joints
        q = self.config.joints_rad(ticks[:n])
        g = np.array([self.config.gripper.closure(int(ticks[n]))]) if self.config.gripper else np.zeros(0)
        return q, g


def arm_configs(robot: str) -> tuple[GelloConfig, ...]:
    """Every arm's Gello config of ``robot`` (saved or default), in arm order (one for a one-arm robot)."""
    from dfmp.robots.spec import get_robot_spec

    spec = get_robot_spec(robot)
    if spec.n_arms == 1:
        return (GelloConfig.load(robot),)
    return tuple(GelloConfig.load(robot, a.prefix.rstrip("/") or a.name) for a in spec.arms)


@register_leader("gello")
class GelloLeader(Leader):
    """Gello arms, one serial bus per arm, read as one leader (a robot of several arms has one Gello per arm).

    Args:
        config: a :class:`GelloConfig` (one arm), a sequence of them (one per arm, in arm order), or a robot
            name whose arms' configs are loaded (:func:`arm_configs`).
        port: the serial device of a one-arm Gello, or one per arm: ``"left=/dev/ttyUSB0,right=/dev/ttyUSB1"``,
            ``["left=...", "right=..."]`` or ``{"left": ..., "right": ...}`` (keys: the configs' ``arm``).
        baud: overrides each config's ``baud`` [bit/s].
        clock: stamps readings.

    With several buses, :meth:`read` reads them at the same time (one thread per extra bus): a reading
    costs the slowest bus's sync read, not their sum; q and gripper are concatenated in arm order and
    stamped once, when the last bus answered.
    """

    def __init__(self, config: GelloConfig | Sequence[GelloConfig] | str, port: str | Sequence[str] | Mapping[str, str],
                 baud: int | None = None, clock: Clock | None = None) -> None:
        configs = arm_configs(config) if isinstance(config, str) else (config,) if isinstance(config, GelloConfig) else tuple(config)
        if not configs:
            raise LeaderError("the gello leader needs at least one arm's config")
        if len(configs) == 1 and isinstance(port, str) and "=" not in port:
            ports = [port]
        else:
            ports = list(_per_arm_ports(configs, port).values())
        self.buses = tuple(GelloBus(c, p, baud) for c, p in zip(configs, ports, strict=True))
        self.config = configs[0]
        self.port = ",".join(f"{c.arm}={p}" if c.arm else p for c, p in zip(configs, ports, strict=True))
        self.baud = self.buses[0].baud
        self.clock = clock or WallClock()
        self.n_joints = sum(c.n_joints for c in configs)
        self.n_grippers = sum(1 for c in configs if c.gripper)
        self._pool: ThreadPoolExecutor | None = None
        self.rejected = 0

    needs_port = True

    @classmethod
    def options(cls, robot: str, task: str, port: str) -> dict:
        return {"config": robot, "port": port}

    @classmethod
    def calibration_json(cls, robot: str) -> str:
        configs = arm_configs(robot)
        if len(configs) == 1:
            return configs[0].to_json()
        return json.dumps({c.arm: json.loads(c.to_json()) for c in configs}, indent=2)

    @property
    def reads(self) -> int:
        """Completed reads of the slowest bus (every bus is read once per :meth:`read`)."""
        return min(b.reads for b in self.buses)

    @property
    def errors(self) -> int:
        """Failed bus reads, summed over the buses."""
        return sum(b.errors for b in self.buses)

    def connect(self) -> None:
        """Connect every bus (ping, torque off); a bus that fails closes the ones already open."""
        try:
            for b in self.buses:
                b.connect()
        except BaseException:
            self.close()
            raise
        if len(self.buses) > 1:
            self._pool = ThreadPoolExecutor(len(self.buses) - 1, thread_name_prefix="gello-bus")

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        for b in self.buses:
            b.close()

    def read_ticks(self) -> np.ndarray:
        """One arm's Gello: present position of every servo (joints, then gripper) [ticks] (n [+1],)."""
        if len(self.buses) != 1:
            raise LeaderError(f"read_ticks reads one arm's Gello; this leader has {len(self.buses)} (read each bus)")
        return self.buses[0].read_ticks()

    def read(self) -> LeaderReading:
        """One reading of every arm; a failed bus read or a non-finite result raises :class:`LeaderError`
        and is counted (``errors`` / ``rejected``), so the caller skips the cycle and keeps going."""
        if self._pool is None:
            ticks = [b.read_ticks() for b in self.buses]
        else:
            futures = [self._pool.submit(b.read_ticks) for b in self.buses[1:]]
            first = self.buses[0].read_ticks
            ticks = [_first_then(first, futures)] + [f.result() for f in futures]
        stamp = self.clock.now_ns()
        parts = [b.joints_and_gripper(t) for b, t in zip(self.buses, ticks, strict=True)]
        q = np.concatenate([p[0] for p in parts])
        g = np.concatenate([p[1] for p in parts])
        try:
            return LeaderReading(stamp, q, g)
        except LeaderError as e:
            self.rejected += 1
            shown = ticks[0].tolist() if len(ticks) == 1 else [t.tolist() for t in ticks]
            raise LeaderError(f"gello on {self.port}: ticks {shown} gave a reading that is not finite ({e})") from None


def _first_then(read: Callable[[], np.ndarray], futures: list) -> np.ndarray:
    """Read the first bus in this thread; when it fails, still wait for the other buses (no read left in flight)."""
    try:
        return read()
    except BaseException:
        for f in futures:
            f.exception()
        raise


def _per_arm_ports(configs: Sequence[GelloConfig], port: str | Sequence[str] | Mapping[str, str]) -> dict[str, str]:
    """One serial port per arm config (keyed by ``config.arm``); the error names the arms and the option."""
    from dfmp.robots.drivers.composite import parse_per_arm
    from dfmp.robots.spec import get_robot_spec

    robot = configs[0].robot
    if any(not c.arm for c in configs) or any(c.robot != robot for c in configs):
        raise LeaderError("several Gello configs must be the arms of one robot (each with its arm key)")
    spec = get_robot_spec(robot)
    keys = [a.prefix.rstrip("/") or a.name for a in spec.arms]
    if [c.arm for c in configs] != keys:
        raise LeaderError(f"{robot} has arms {keys}; the Gello configs are for {[c.arm for c in configs]}")
    return parse_per_arm(port, spec, "--port", error=LeaderError)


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


__all__ = ["GelloBus", "GelloConfig", "GelloLeader", "arm_configs", "calibrate_gello", "gripper_from_readings"]
