"""Safety layer: what may reach a robot's interpolator, decided once per driver cycle.

It sits in the robot node, in front of every driver (sim, UR5, Franka), not in the policy:

- **rejection** — a command with NaN/Inf, or with the wrong number of joints or grippers, is
  refused whole; the previous target stays and the watchdog is not refreshed;
- **position limits** — targets are clamped into ``[q_min + margin, q_max - margin]``;
- **rate limit** — a target may move away from the last accepted target by at most
  ``v_max · Δt`` (Δt = time since that target, at least one cycle), so a jump in the stream
  is clamped rather than replayed as a lurch (the first target after a reset is bounded by the
  position limits only: ruckig turns it into a v/a/j-limited move); the gripper is clamped into [0, 1];
- **collision** — on a robot with several arms (or when asked), the straight joint-space move from the
  last accepted target to the new one is swept in steps of ``sweep_step_rad``
  (:meth:`dfmp.robots.collision.CollisionChecker.sweep`): links of different arms must stay
  ``arm_margin_m`` apart and arm links ``table_margin_m`` above the table; the target is clamped to the
  furthest clear point of the move; when not even its first step is clear, the arm heading in is held
  while the others move, and when that is not clear either the target is refused (each counted as
  ``collision``, with the pair and its distance in the reason);
- **watchdog** — no fresh accepted command within ``watchdog_timeout_s`` → decelerate and hold;
- **e-stop** — a latch: once set, every cycle holds until :meth:`SafetyLayer.clear_estop`, and
  tracking resumes only with a command that arrives after the clear;
- **last line** — :meth:`SafetyLayer.limit_sample` clamps every dense sample sent to the
  hardware into the limits and to ``v_max · dt`` from the previous sample, and counts violations
  (there should be none: the interpolator plans within the limits).

One call per cycle, :meth:`SafetyLayer.filter`, returns a :class:`SafetyOutput` that says what
happened (a status and a reason) and what to do (a new target, or hold).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np

from dfmp.robots.errors import RobotError

if TYPE_CHECKING:
    from dfmp.robots.collision import CollisionChecker
    from dfmp.robots.spec import RobotSpec


class SafetyError(RobotError):
    """Invalid safety configuration."""


class SafetyStatus(Enum):
    """What the safety layer did in one cycle."""

    OK = "ok"  # a fresh command was accepted as it came, or the last one is still being tracked
    CLAMPED = "clamped"  # a fresh command was accepted after clamping (position or rate limit)
    REJECTED = "rejected"  # a fresh command was refused (non-finite, wrong length); previous target kept
    IDLE = "idle"  # no command accepted yet: hold where the robot is
    STALE = "stale"  # the watchdog fired: no fresh command within the timeout -> hold
    ESTOP = "estop"  # the e-stop latch is set -> hold


@dataclass(frozen=True)
class SafetyConfig:
    """Safety parameters.

    Attributes:
        watchdog_timeout_s: longest gap between fresh commands before holding [s].
        position_margin_rad: targets are kept this far inside the position limits [rad].
        rate_scale: fraction of ``v_max`` a target may move per second of stream time.
        feedforward_gap_s: the stream's velocity (difference of the last two accepted targets over
            their arrival gap) is passed on as ``qd_target`` when that gap is at most this [s];
            0 turns the feed-forward off (every target is then reached at rest).
        collision: check arm–arm and arm–table clearance of every new target (None: when the robot has
            more than one arm).
        arm_margin_m: smallest allowed distance between links of different arms [m].
        table_z_m: table top height in the robot frame [m] (None: no table check).
        table_margin_m: smallest allowed height of an arm link above the table [m].
        sweep_step_rad: largest per-joint step between the clearance checks of one move [rad].
    """

    watchdog_timeout_s: float = 0.25
    position_margin_rad: float = 0.0
    rate_scale: float = 1.0
    feedforward_gap_s: float = 0.1
    collision: bool | None = None
    arm_margin_m: float = 0.03
    table_z_m: float | None = 0.0
    table_margin_m: float = 0.01
    sweep_step_rad: float = 0.05

    def __post_init__(self) -> None:
        if not (0.0 < self.watchdog_timeout_s <= 10.0):
            raise SafetyError(f"watchdog_timeout_s must be in (0, 10] s, got {self.watchdog_timeout_s!r}")
        if not (0.0 <= self.position_margin_rad < 0.5):
            raise SafetyError(f"position_margin_rad must be in [0, 0.5) rad, got {self.position_margin_rad!r}")
        if not (0.0 < self.rate_scale <= 1.0):
            raise SafetyError(f"rate_scale must be in (0, 1], got {self.rate_scale!r}")
        if not (0.0 <= self.feedforward_gap_s <= 1.0):
            raise SafetyError(f"feedforward_gap_s must be in [0, 1] s (0 = off), got {self.feedforward_gap_s!r}")
        for name in ("arm_margin_m", "table_margin_m"):
            if not (0.0 <= getattr(self, name) < 0.5):
                raise SafetyError(f"{name} must be in [0, 0.5) m, got {getattr(self, name)!r}")
        if self.table_z_m is not None and not math.isfinite(self.table_z_m):
            raise SafetyError(f"table_z_m must be finite (None: no table check), got {self.table_z_m!r}")
        if not (0.0 < self.sweep_step_rad <= 0.5):
            raise SafetyError(f"sweep_step_rad must be in (0, 0.5] rad, got {self.sweep_step_rad!r}")

    def checks_collision(self, n_arms: int) -> bool:
        """Whether a robot with ``n_arms`` arms gets the clearance check under this config."""
        return n_arms > 1 if self.collision is None else bool(self.collision)


@dataclass(frozen=True, eq=False)
class SafetyOutput:
    """The verdict of one cycle.

    Attributes:
        status: what happened (see :class:`SafetyStatus`).
        reason: a human-readable reason ("" when OK).
        hold: decelerate and hold (watchdog, e-stop, nothing accepted yet).
        new_target: ``q_target`` is a newly accepted target to plan toward.
        q_target: (n,) the current safe joint target [rad] (the hold point's reference when holding).
        gripper: (g,) the current safe gripper target in [0, 1].
        qd_target: (n,) the stream's velocity at ``q_target`` [rad/s] (zeros when the feed-forward
            is off or the last two targets are too far apart in time); within ``v_max``.
    """

    status: SafetyStatus
    reason: str
    hold: bool
    new_target: bool
    q_target: np.ndarray
    gripper: np.ndarray
    qd_target: np.ndarray


@dataclass(frozen=True, eq=False)
class Command:
    """A sparse joint command as it arrived: targets (n,) [rad], grippers (g,) in [0, 1], arrival [ns]."""

    q: np.ndarray
    gripper: np.ndarray
    arrival_ns: int
    source: str = ""


class SafetyLayer:
    """Validates a robot's command stream; one :meth:`filter` call per driver cycle.

    Args:
        spec: the robot (limits ``q_min``/``q_max`` [rad], ``v_max`` [rad/s], ``n_joints``, ``n_arms``).
        config: thresholds; defaults when None.
        dt_s: the driver's cycle [s]; ``1 / spec.driver_hz`` when None.
    """

    def __init__(self, spec: RobotSpec, config: SafetyConfig | None = None, dt_s: float | None = None) -> None:
        self.spec = spec
        self.config = config if config is not None else SafetyConfig()
        self.dt_s = 1.0 / float(spec.driver_hz) if dt_s is None else float(dt_s)
        if not self.dt_s > 0:
            raise SafetyError(f"dt_s must be > 0, got {dt_s!r}")
        self.n = int(spec.n_joints)
        self.g = int(spec.n_arms)
        m = self.config.position_margin_rad
        self.q_lo = np.asarray(spec.q_min, float) + m
        self.q_hi = np.asarray(spec.q_max, float) - m
        self.q_min = np.asarray(spec.q_min, float)
        self.q_max = np.asarray(spec.q_max, float)
        self.v_max = np.asarray(spec.v_max, float)
        self.counters: Counter[str] = Counter()
        self._q_target = np.clip(np.asarray(spec.q_home, float), self.q_lo, self.q_hi)
        self._qd_target = np.zeros(self.n)
        self._gripper = np.zeros(self.g)
        self._last_fresh_ns: int | None = None
        self._target_ns: int | None = None
        self._estop_reason: str | None = None
        self._estop_ns = -1
        self._stale = False
        self.collision: CollisionChecker | None = None
        if self.config.checks_collision(spec.n_arms):
            from dfmp.robots.collision import CollisionChecker

            c = self.config
            self.collision = CollisionChecker(spec, c.arm_margin_m, c.table_z_m, c.table_margin_m)

    # ------------------------------------------------------------------ state

    def reset(self, q: np.ndarray, gripper: np.ndarray | None = None) -> None:
        """Forget the stream; the robot is at ``q`` (n,) [rad]: hold there until a fresh command.

        The e-stop latch is *not* cleared by a reset.
        """
        q = np.asarray(q, float).reshape(-1)
        if q.shape != (self.n,) or not np.all(np.isfinite(q)):
            raise SafetyError(f"reset needs {self.n} finite joint positions, got {q.tolist()}")
        self._q_target = np.clip(q, self.q_lo, self.q_hi)
        self._qd_target = np.zeros(self.n)
        if gripper is not None:
            g = np.asarray(gripper, float).reshape(self.g)
            # an unreadable gripper (NaN from the backend) is taken as open, never propagated
            self._gripper = np.clip(np.where(np.isfinite(g), g, 0.0), 0.0, 1.0)
        self._last_fresh_ns = None
        self._target_ns = None
        self._stale = False

    def estop(self, reason: str = "e-stop") -> None:
        """Latch the e-stop: hold from the next cycle on, until :meth:`clear_estop`."""
        if self._estop_reason is None:
            self.counters["estop"] += 1
        self._estop_reason = reason or "e-stop"

    def clear_estop(self, now_ns: int) -> None:
        """Release the latch; tracking resumes only with a command arriving after ``now_ns`` [ns]."""
        self._estop_reason = None
        self._estop_ns = int(now_ns)
        self._last_fresh_ns = None

    @property
    def estopped(self) -> bool:
        return self._estop_reason is not None

    # ------------------------------------------------------------------ the cycle

    def _validate(self, cmd: Command) -> tuple[np.ndarray, np.ndarray, str] | str:
        """(q, gripper, clamp reason) of a valid command, or the reason it is refused."""
        q = np.asarray(cmd.q, dtype=float).reshape(-1)
        if q.shape != (self.n,):
            return f"command has {q.size} joint targets, {self.spec.name} has {self.n}"
        gr = np.asarray(cmd.gripper, dtype=float).reshape(-1)
        if gr.size not in (0, self.g):
            return f"command has {gr.size} gripper targets, {self.spec.name} has {self.g} (or send none)"
        bad = ~np.isfinite(q)
        if bad.any():
            return f"non-finite joint target at index {np.flatnonzero(bad).tolist()}: {q.tolist()}"
        if not np.all(np.isfinite(gr)):
            return f"non-finite gripper target: {gr.tolist()}"
        reasons = []
        qc = np.clip(q, self.q_lo, self.q_hi)
        if not np.array_equal(qc, q):
            idx = np.flatnonzero(qc != q).tolist()
            reasons.append(f"position limit on joint(s) {idx}")
        if self._target_ns is not None:
            dt = max((cmd.arrival_ns - self._target_ns) * 1e-9, self.dt_s)
            step = self.v_max * self.config.rate_scale * dt
            qr = np.clip(qc, self._q_target - step, self._q_target + step)
            if not np.array_equal(qr, qc):
                idx = np.flatnonzero(qr != qc).tolist()
                reasons.append(f"rate limit on joint(s) {idx}")
            qc = qr
        grc = self._gripper if gr.size == 0 else np.clip(gr, 0.0, 1.0)
        if gr.size and not np.array_equal(grc, gr):
            reasons.append("gripper outside [0, 1]")
        if self.collision is not None:
            checked = self._clear_move(qc)
            if isinstance(checked, str):
                return checked
            qc, why = checked
            if why:
                reasons.append(why)
        return qc, grc, "; ".join(reasons)

    def _clear_move(self, q: np.ndarray) -> tuple[np.ndarray, str] | str:
        """The clear part of the move to ``q`` (n,) [rad] and why it was cut ("" if it was not), or why it is refused.

        The move is cut at its first unsafe step; when not even that step is clear, each arm in turn is
        held at its target while the others move (the arm that heads into the other is held, the rest
        follows); when that is not clear either, the target is refused.
        """
        cc, step = self.collision, self.config.sweep_step_rad
        if cc is None:
            return q, ""
        q_ok, hit = cc.sweep(self._q_target, q, step)
        if hit is None:
            return q, ""
        self.counters["collision"] += 1
        why = f"collision: {hit.what} {hit.distance_m * 1e3:.0f} mm apart (margin {hit.margin_m * 1e3:.0f} mm)"
        if not np.array_equal(q_ok, self._q_target):
            return q_ok, why
        for arm, sl in zip(self.spec.arms, self.spec.joint_slices(), strict=True):
            if len(self.spec.arms) < 2 or np.array_equal(q[sl], self._q_target[sl]):
                continue
            q_alt = q.copy()
            q_alt[sl] = self._q_target[sl]
            if not np.array_equal(q_alt, self._q_target) and cc.sweep(self._q_target, q_alt, step)[1] is None:
                return q_alt, f"{why}; {arm.prefix.rstrip('/') or arm.name} held"
        return why


    def _out(self, status: SafetyStatus, reason: str, hold: bool, new: bool = False) -> SafetyOutput:
        return SafetyOutput(status, reason, hold, new, self._q_target.copy(), self._gripper.copy(), self._qd_target.copy())

    def filter(self, now_ns: int, command: Command | None = None) -> SafetyOutput:
        """Judge one cycle at ``now_ns`` [ns], given the newest command that arrived since the last cycle."""
        self.counters["cycles"] += 1
        if self._estop_reason is not None:
            if command is not None:
                self.counters["ignored_estop"] += 1
            return self._out(SafetyStatus.ESTOP, self._estop_reason, hold=True)
        verdict: SafetyOutput | None = None
        if command is not None and command.arrival_ns <= self._estop_ns:
            self.counters["ignored_estop"] += 1
            command = None
        if command is not None:
            self.counters["commands"] += 1
            checked = self._validate(command)
            if isinstance(checked, str):
                self.counters["rejected"] += 1
                verdict = self._out(SafetyStatus.REJECTED, checked, hold=False)
            else:
                q, gr, why = checked
                gap_s = None if self._target_ns is None else (command.arrival_ns - self._target_ns) * 1e-9
                if gap_s is not None and 0.0 < gap_s <= self.config.feedforward_gap_s:
                    self._qd_target = np.clip((q - self._q_target) / gap_s, -self.v_max, self.v_max)
                else:
                    self._qd_target = np.zeros(self.n)
                self._q_target, self._gripper = q, gr
                self._target_ns = command.arrival_ns
                self._last_fresh_ns = command.arrival_ns
                self._stale = False
                if why:
                    self.counters["clamped"] += 1
                    verdict = self._out(SafetyStatus.CLAMPED, why, hold=False, new=True)
                else:
                    verdict = self._out(SafetyStatus.OK, "", hold=False, new=True)
        if self._last_fresh_ns is None:
            if verdict is not None:  # a refused first command: say why, and keep holding
                return self._out(verdict.status, verdict.reason, hold=True)
            return self._out(SafetyStatus.IDLE, "no command accepted yet", hold=True)
        age_s = (now_ns - self._last_fresh_ns) * 1e-9
        if age_s > self.config.watchdog_timeout_s:
            if not self._stale:
                self.counters["stale"] += 1
                self._stale = True
            return self._out(
                SafetyStatus.STALE,
                f"no fresh command for {age_s * 1e3:.0f} ms (timeout {self.config.watchdog_timeout_s * 1e3:.0f} ms)",
                hold=True,
            )
        return verdict if verdict is not None else self._out(SafetyStatus.OK, "", hold=False)

    def limit_sample(self, q_prev: np.ndarray, q_next: np.ndarray, dt_s: float | None = None) -> np.ndarray:
        """Last line before the hardware: ``q_next`` (n,) clamped into the limits and within ``v_max·dt`` of ``q_prev``."""
        dt = self.dt_s if dt_s is None else dt_s
        q_next = np.asarray(q_next, float)
        if not np.all(np.isfinite(q_next)):  # np.minimum/maximum pass NaN through: stay where we are
            self.counters["sample_clamped"] += 1
            return np.asarray(q_prev, float).copy()
        step = self.v_max * dt * (1.0 + 1e-6) + 1e-12
        q = np.minimum(np.maximum(q_next, q_prev - step), q_prev + step)
        q = np.minimum(np.maximum(q, self.q_min), self.q_max)
        if not np.array_equal(q, q_next):
            self.counters["sample_clamped"] += 1
        return q

    def __repr__(self) -> str:
        return f"SafetyLayer({self.spec.name}, {self.config}, estop={self.estopped}, counters={dict(self.counters)})"
