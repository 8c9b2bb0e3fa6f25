"""Gello leader configuration: servo ids, signs, offsets, gripper, calibration pose — per robot.

Files are JSON. Each robot's module (:mod:`dfmp.robots.models`) carries its default as plain data
(``register_robot(..., leaders={"gello": {...}})``, offsets zero until calibrated); ``dfmp calibrate
gello`` writes a calibrated copy to :func:`user_config_path`, which :meth:`GelloConfig.load` prefers
when it exists. A robot of several arms has one Gello (one bus, one file) per arm: ``load(robot, arm)``
reads ``gello/<robot>.<arm>.json``, else the robot's own per-arm default (``leaders={"gello": {"left":
{...}}}``), else the default of the single-arm robot named after the arm model (``panda``).

Joint convention (as GELLO): ``q = (raw - offset) · sign`` with ``raw = ticks · π / 2048`` [rad];
offsets are multiples of π/2 found by :func:`calibrate_offsets`. The gripper servo maps linearly
from ``open_ticks`` (0) to ``closed_ticks`` (1), clipped to [0, 1].
"""

from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dfmp.collect.errors import LeaderError

TICKS_PER_PI = 2048
VALID_BAUDS = (9600, 57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000)


def ticks_to_rad(ticks: np.ndarray | int) -> np.ndarray:
    """Servo ticks (4096 per turn) -> [rad]."""
    return np.asarray(ticks, dtype=np.float64) * (math.pi / TICKS_PER_PI)


def user_config_path(robot: str, arm: str = "") -> Path:
    """Where a calibrated configuration for ``robot`` (its arm ``arm`` when it has several) is saved:
    ``$DFMP_CONFIG_DIR`` or ~/.config/dfmp, then ``gello/<robot>[.<arm>].json``."""
    base = Path(os.environ.get("DFMP_CONFIG_DIR", Path.home() / ".config" / "dfmp"))
    return base / "gello" / (f"{robot}.{arm}.json" if arm else f"{robot}.json")


@dataclass(frozen=True)
class GripperConfig:
    """The gripper trigger servo: its id and its readings fully open / fully closed [ticks]."""

    id: int
    open_ticks: int
    closed_ticks: int

    def __post_init__(self) -> None:
        if self.open_ticks == self.closed_ticks:
            raise LeaderError(f"gripper open_ticks and closed_ticks are both {self.open_ticks}; they must differ")

    def closure(self, ticks: int) -> float:
        """Gripper closure in [0, 1] for a reading [ticks]."""
        return float(np.clip((ticks - self.open_ticks) / (self.closed_ticks - self.open_ticks), 0.0, 1.0))


@dataclass(frozen=True)
class GelloConfig:
    """One Gello arm.

    Attributes:
        robot: follower robot name (``ur5``, ``panda``).
        ids: (n,) Dynamixel ids of the joints, in joint order.
        signs: (n,) +1 or -1 per joint.
        offsets_rad: (n,) offsets [rad], multiples of π/2 once calibrated.
        calibration_pose_rad: (n,) the follower's joint pose to hold the leader in for calibration.
        gripper: the gripper servo, or None.
        baud: bus rate [bit/s].
        arm: the follower arm's key (``left``) when the robot has several arms, else "".
    """

    robot: str
    ids: tuple[int, ...]
    signs: tuple[float, ...]
    offsets_rad: tuple[float, ...]
    calibration_pose_rad: tuple[float, ...]
    gripper: GripperConfig | None = None
    baud: int = 57600
    notes: dict[str, str] = field(default_factory=dict)
    arm: str = ""

    def __post_init__(self) -> None:
        n = len(self.ids)
        for name in ("signs", "offsets_rad", "calibration_pose_rad"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != n:
                raise LeaderError(f"gello config {self.robot!r}: {name} has {len(v)} entries for {n} ids {self.ids}")
            if not all(math.isfinite(x) for x in v):
                raise LeaderError(f"gello config {self.robot!r}: {name} must be finite, got {v}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "ids", tuple(int(i) for i in self.ids))
        if any(s not in (1.0, -1.0) for s in self.signs):
            raise LeaderError(f"gello config {self.robot!r}: signs must be +1 or -1, got {self.signs}")
        all_ids = list(self.ids) + ([self.gripper.id] if self.gripper else [])
        if len(set(all_ids)) != len(all_ids) or any(not 0 <= i <= 252 for i in all_ids):
            raise LeaderError(f"gello config {self.robot!r}: ids must be unique and in [0, 252], got {all_ids}")
        if self.baud not in VALID_BAUDS:
            raise LeaderError(f"gello config {self.robot!r}: baud {self.baud} not in {VALID_BAUDS}")

    @property
    def n_joints(self) -> int:
        return len(self.ids)

    @property
    def all_ids(self) -> tuple[int, ...]:
        """Joint ids then the gripper id (the sync-read order)."""
        return self.ids + ((self.gripper.id,) if self.gripper else ())

    def joints_rad(self, ticks: np.ndarray) -> np.ndarray:
        """Joint positions [rad] (n,) from joint-servo readings [ticks] (n,)."""
        return (ticks_to_rad(ticks) - np.asarray(self.offsets_rad)) * np.asarray(self.signs)

    def with_offsets(self, offsets_rad: np.ndarray) -> GelloConfig:
        from dataclasses import replace

        return replace(self, offsets_rad=tuple(float(x) for x in offsets_rad))

    def calibrated(self, cal: Calibration) -> GelloConfig:
        """This config marked calibrated: the shipped ``"uncalibrated: run ..."`` status note is replaced
        by the date and the worst residual of the fit ``cal``."""
        import time
        from dataclasses import replace

        status = f"calibrated {time.strftime('%Y-%m-%d')}, worst residual {float(np.max(cal.residual_rad)):.3f} rad"
        return replace(self, notes={**self.notes, "status": status})

    def with_gripper(self, gripper: GripperConfig | None) -> GelloConfig:
        from dataclasses import replace

        return replace(self, gripper=gripper)

    # ------------------------------------------------------------------ files
    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @classmethod
    def from_dict(cls, d: dict) -> GelloConfig:
        d = dict(d)
        g = d.pop("gripper", None)
        try:
            return cls(**d, gripper=GripperConfig(**g) if g else None)
        except TypeError as e:
            raise LeaderError(f"bad gello config: {e}") from None

    @classmethod
    def from_file(cls, path: str | Path) -> GelloConfig:
        p = Path(path)
        try:
            return cls.from_dict(json.loads(p.read_text()))
        except (OSError, json.JSONDecodeError) as e:
            raise LeaderError(f"cannot read gello config {p}: {e}") from None

    @classmethod
    def load(cls, robot: str, arm: str = "") -> GelloConfig:
        """The calibrated config for ``robot`` (its arm ``arm`` if it has several) if one was saved, else the default."""
        from dfmp.robots.spec import ROBOTS, get_robot_spec

        user = user_config_path(robot, arm)
        if user.exists():
            return cls.from_file(user)
        if robot not in ROBOTS:
            have = [r for r in ROBOTS if "gello" in ROBOTS[r].leaders]
            raise LeaderError(f"no gello config for robot {robot!r}; robots with one: {have}")
        arms = get_robot_spec(robot).arms
        keys = [a.prefix.rstrip("/") or a.name for a in arms]
        if len(arms) > 1 or arm:
            if arm not in keys:
                raise LeaderError(f"robot {robot!r} has arms {keys}: pick one Gello per arm (--arm {keys[0]}), got {arm!r}")
            own = ROBOTS[robot].leaders.get("gello", {})
            model = arms[keys.index(arm)].name
            if arm in own:
                default = dict(own[arm])
            elif model in ROBOTS and "gello" in ROBOTS[model].leaders:
                default = dict(ROBOTS[model].leaders["gello"])
            else:
                raise LeaderError(f"no gello config for arm {arm!r} of {robot!r} (nor for its arm model {model!r})")
            default["notes"] = {"status": f"uncalibrated: run `dfmp calibrate gello --robot {robot} --arm {arm} --port PORT`"}
            return cls.from_dict({**copy.deepcopy(default), "robot": robot, "arm": arm})
        if "gello" not in ROBOTS[robot].leaders:
            have = [r for r in ROBOTS if "gello" in ROBOTS[r].leaders]
            raise LeaderError(f"no gello config for robot {robot!r}; robots with one: {have}")
        return cls.from_dict({"robot": robot, **copy.deepcopy(dict(ROBOTS[robot].leaders["gello"]))})

    def save(self, path: str | Path | None = None) -> Path:
        """Write this config as JSON (default: :func:`user_config_path`) and return the path."""
        p = Path(path) if path is not None else user_config_path(self.robot, self.arm)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(".json.tmp")
        tmp.write_text(self.to_json())
        tmp.replace(p)
        return p


@dataclass(frozen=True)
class Calibration:
    """Result of :func:`calibrate_offsets`: offsets (n,) [rad] and residuals (n,) [rad]."""

    offsets_rad: np.ndarray
    residual_rad: np.ndarray


def calibrate_offsets(raw_rad: np.ndarray, pose_rad: np.ndarray, signs: np.ndarray) -> Calibration:
    """Offsets, in multiples of π/2, that make ``(raw − offset)·sign`` closest to ``pose_rad``.

    Args:
        raw_rad: (n,) servo readings [rad] while the leader is held in the calibration pose.
        pose_rad: (n,) the calibration pose in the follower's convention [rad].
        signs: (n,) ±1.

    Returns:
        offsets (n,) [rad] and the residual |(raw − offset)·sign − pose| (n,) [rad], ≤ π/4 always;
        a large residual means the leader was not in the pose.
    """
    raw = np.asarray(raw_rad, dtype=np.float64)
    pose = np.asarray(pose_rad, dtype=np.float64)
    s = np.asarray(signs, dtype=np.float64)
    if not raw.shape == pose.shape == s.shape or raw.ndim != 1:
        raise LeaderError(f"calibrate_offsets: shapes differ: raw {raw.shape}, pose {pose.shape}, signs {s.shape}")
    quarter = math.pi / 2
    offsets = np.round((raw - s * pose) / quarter) * quarter
    residual = np.abs((raw - offsets) * s - pose)
    return Calibration(offsets, residual)
