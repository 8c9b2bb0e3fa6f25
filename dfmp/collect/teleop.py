"""Teleop bridge: leader readings -> joint commands for the follower, with a safe start.

States (one :meth:`TeleopBridge.step` per leader reading)::

    REFUSED ──(leader within max_start_gap_rad of follower on every joint)──▶ RAMPING
    RAMPING ──(command within done_tol_rad of the leader)──▶ FOLLOWING
    FOLLOWING: command = leader (every step)

While REFUSED, no command is produced and the output names the joints that are too far apart and
by how much. While RAMPING, the command moves from the follower's position toward the (moving)
leader at no more than ``ramp_speed_rad_s``. The bridge does no I/O: a node feeds it readings and
follower states and publishes the commands it returns. A non-finite leader sample never reaches
the ramp or a command: :class:`LeaderReading` refuses it, and :meth:`TeleopBridge.step_sample`
drops and counts it (``rejected``) without changing the phase.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from dfmp.clock import NS_PER_S
from dfmp.collect.errors import AlignmentError, LeaderError
from dfmp.collect.leaders.base import LeaderReading
from dfmp.messages import JointCommand


class TeleopPhase(Enum):
    REFUSED = "refused"
    RAMPING = "ramping"
    FOLLOWING = "following"


@dataclass(frozen=True)
class TeleopConfig:
    """Attributes:
    max_start_gap_rad: largest |leader − follower| on any joint allowed to start [rad].
    ramp_speed_rad_s: ramp speed limit per joint [rad/s].
    done_tol_rad: the ramp ends once every joint is this close to the leader [rad].
    source: ``JointCommand.source`` of the commands.
    """

    max_start_gap_rad: float = 0.8
    ramp_speed_rad_s: float = 0.5
    done_tol_rad: float = 0.01
    source: str = "teleop"

    def __post_init__(self) -> None:
        for name in ("max_start_gap_rad", "ramp_speed_rad_s", "done_tol_rad"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise AlignmentError(f"TeleopConfig.{name} must be a finite number > 0, got {v}")


@dataclass(frozen=True)
class JointGap:
    """One joint too far apart: its index, name, and leader − follower [rad]."""

    index: int
    name: str
    gap_rad: float

    def __str__(self) -> str:
        return f"{self.name} {self.gap_rad:+.3f} rad"


@dataclass(frozen=True, eq=False)
class TeleopOutput:
    """What one step did.

    Attributes:
        phase: the bridge's phase after this step.
        command: the command to send, or None while REFUSED.
        max_gap_rad: largest |leader − follower| this step [rad].
        gaps: joints over the start threshold (only filled while REFUSED).
        message: a one-line human-readable status.
    """

    phase: TeleopPhase
    command: JointCommand | None
    max_gap_rad: float
    gaps: tuple[JointGap, ...] = ()
    message: str = ""


def alignment_gaps(leader_q: np.ndarray, follower_q: np.ndarray, threshold_rad: float, names: Sequence[str] | None = None) -> list[JointGap]:
    """Joints where |leader − follower| > ``threshold_rad`` (both (n,) [rad]), worst first."""
    lq, fq = np.asarray(leader_q, float), np.asarray(follower_q, float)
    if lq.shape != fq.shape:
        raise AlignmentError(f"leader has {lq.shape} joints, follower {fq.shape}")
    names = list(names) if names is not None else [f"joint{i}" for i in range(lq.shape[0])]
    d = lq - fq
    bad = [JointGap(i, names[i], float(d[i])) for i in np.flatnonzero(~(np.abs(d) <= threshold_rad))]
    return sorted(bad, key=lambda g: -abs(g.gap_rad))


class TeleopBridge:
    """Turns leader readings into follower commands; see the module docstring for the phases.

    Args:
        config: thresholds and speeds.
        joint_names: (n,) names used in messages (default ``joint0..``).
    """

    def __init__(self, config: TeleopConfig | None = None, joint_names: Sequence[str] | None = None) -> None:
        self.config = config or TeleopConfig()
        self.joint_names = tuple(joint_names) if joint_names is not None else None
        self.phase = TeleopPhase.REFUSED
        self._cmd: np.ndarray | None = None
        self._last_ns: int | None = None
        self.rejected = 0

    def reset(self) -> None:
        """Back to REFUSED: the next step checks the alignment again."""
        self.phase = TeleopPhase.REFUSED
        self._cmd = None
        self._last_ns = None

    def step_sample(self, stamp_ns: int, q: np.ndarray, gripper: np.ndarray, follower_q: np.ndarray) -> TeleopOutput | None:
        """:meth:`step` on a raw leader sample (e.g. off the bus): q (n,) [rad], gripper (g,).

        A sample that is not a valid :class:`LeaderReading` (NaN/Inf, wrong rank) is dropped and
        counted in :attr:`rejected`; it returns None and leaves the phase and the ramp untouched.
        """
        try:
            reading = LeaderReading(stamp_ns, q, gripper)
        except LeaderError:
            self.rejected += 1
            return None
        return self.step(reading, follower_q)

    def step(self, reading: LeaderReading, follower_q: np.ndarray) -> TeleopOutput:
        """Advance one leader reading; ``follower_q`` (n,) [rad] is the follower's measured position."""
        cfg = self.config
        fq = np.asarray(follower_q, dtype=np.float64)
        if fq.shape != reading.q.shape:
            raise AlignmentError(f"leader has {reading.q.shape[0]} joints, follower {fq.shape[0]} joints")
        gap = float(np.max(np.abs(reading.q - fq))) if fq.size else 0.0
        if self.phase is TeleopPhase.REFUSED:
            gaps = alignment_gaps(reading.q, fq, cfg.max_start_gap_rad, self.joint_names)
            if gaps:
                msg = f"leader and follower differ by more than {cfg.max_start_gap_rad} rad: " + ", ".join(map(str, gaps))
                return TeleopOutput(TeleopPhase.REFUSED, None, gap, tuple(gaps), msg + " — move the leader closer")
            self.phase = TeleopPhase.RAMPING
            self._cmd = fq.copy()
            self._last_ns = reading.stamp_ns
        if self.phase is TeleopPhase.RAMPING:
            dt_s = max(0.0, (reading.stamp_ns - self._last_ns) / NS_PER_S)
            self._last_ns = reading.stamp_ns
            step = cfg.ramp_speed_rad_s * dt_s
            self._cmd = self._cmd + np.clip(reading.q - self._cmd, -step, step)
            if np.max(np.abs(reading.q - self._cmd)) <= cfg.done_tol_rad:
                self.phase = TeleopPhase.FOLLOWING
            else:
                cmd = JointCommand(reading.stamp_ns, self._cmd.copy(), reading.gripper, cfg.source)
                return TeleopOutput(TeleopPhase.RAMPING, cmd, gap, message=f"ramping onto the leader, gap {gap:.3f} rad")
        cmd = JointCommand(reading.stamp_ns, reading.q, reading.gripper, cfg.source)
        return TeleopOutput(TeleopPhase.FOLLOWING, cmd, gap, message="following")
