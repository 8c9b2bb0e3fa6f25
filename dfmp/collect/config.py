"""What ``dfmp collect`` was asked (:class:`CollectConfig`) and what it did (:class:`CollectReport`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from dfmp.collect.errors import CollectError
from dfmp.messages import ACTION_SPACE_NAMES


@dataclass(frozen=True)
class CollectConfig:
    """Everything ``dfmp collect`` was asked (see its --help); ``image_hw`` is (H, W) [px].

    ``sim=False`` drives a real robot: ``driver`` (``ur5``, ``franka``, ``kinematic``) with
    ``driver_kwargs`` (e.g. ``{"host": "192.168.1.10"}``), cameras from ``camera_sources``
    ((name, V4L2 index or file), ...), a gello leader, and episodes ended by the operator.
    ``action_space``: what the dataset's ``data/action`` holds, ``joint`` or ``ee`` (see
    :class:`dfmp.collect.export.ExportConfig`; the MCAP episodes always hold the joint commands).
    """

    robot: str = "ur5"
    task: str = "pick_place"
    leader: str = "scripted"
    episodes: int = 5
    out: Path = Path("data/run")
    fast: bool = True
    cameras: tuple[str, ...] = ("front",)
    image_hw: tuple[int, int] = (96, 96)
    control_hz: float = 30.0
    seed: int = 0
    resume: bool = False
    keep_failures: bool = False
    max_seconds: float = 0.0
    port: str = ""
    leader_hz: float = 100.0
    reset_s: float = 0.5
    sim: bool = True
    driver: str = ""
    driver_kwargs: dict = field(default_factory=dict)
    camera_sources: tuple[tuple[str, str], ...] = ()
    action_space: str = "joint"

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise CollectError(f"episodes must be >= 1, got {self.episodes}")
        for name, low, strict in (("control_hz", 0.0, True), ("leader_hz", 0.0, True), ("reset_s", 0.0, False), ("max_seconds", 0.0, False)):
            v = getattr(self, name)
            ok = isinstance(v, int | float) and math.isfinite(v) and (v > low if strict else v >= low)
            if not ok:
                rule = f"> {low:g}" if strict else f">= {low:g}"
                extra = " (0 = the task's own limit)" if name == "max_seconds" else ""
                raise CollectError(f"{name} must be a finite number {rule}{extra}, got {v!r}")
        if len(self.image_hw) != 2 or min(self.image_hw) < 1:
            raise CollectError(f"image_hw must be (H, W) with both >= 1 px, got {self.image_hw}")
        if self.action_space not in ACTION_SPACE_NAMES:
            raise CollectError(f"--action-space must be joint or ee, got {self.action_space!r}")
        from dfmp.collect.leaders import LEADERS

        leader = LEADERS.get(self.leader)  # an unknown name: the registry's error lists the known ones
        if self.fast and not leader.lockstep:
            raise CollectError(f"--fast runs lock-step, which needs a scripted leader, not {self.leader!r}")
        if leader.needs_port and not self.port:
            raise CollectError(f"the {self.leader} leader needs --port (see `dfmp ports`)")
        if not self.sim and leader.needs_sim:
            devices = [n for n in LEADERS.names() if not LEADERS.get(n).needs_sim]
            raise CollectError(f"the {self.leader} leader plays a sim task's expert; a real robot is teleoperated "
                               f"with a device leader ({', '.join(devices)})")
        if not self.sim and self.fast:
            raise CollectError("--fast (lock-step) needs --sim")


@dataclass(frozen=True)
class CollectReport:
    """Kept / failed (task said no) / discarded counts, output paths, wall time [s]."""

    kept: int
    failed: int
    discarded: int
    episodes_dir: Path
    dataset: Path
    seconds: float
