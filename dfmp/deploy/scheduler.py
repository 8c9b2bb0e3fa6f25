"""The chunk scheduler: which action the robot should execute *now*, from the chunks received so far.

A chunk answers the observation of ``stamp_ns``; its action ``i`` is meant for
``chunk.time_of(i) = stamp_ns + (start_offset + i)·dt_ns``. The scheduler indexes by that time,
never by arrival, so inference latency does not shift the plan: a chunk that arrives 80 ms after
its observation starts ~2.4 steps in, and the actions already in the past are dropped.

Timeline (T_o = 2, T_p = 16, one chunk per T_a = 8 steps, latency ≈ 2 steps)::

    chunk k     |a0 a1 a2 ... a15|                 stamp s_k, start_offset = -(T_o - 1)
    chunk k+1            |b0 b1 b2 ... b15|        stamp s_k + 8·dt, arrives 2 steps later
    executed       a1 .. a10 b3 b4 ...            each at its own time; a0 is the past

Switching between chunks, :class:`SwitchMode`:

- ``REPLACE``: the newest chunk that covers ``now`` wins (a jump at the boundary if it disagrees);
- ``ENSEMBLE``: ACT's temporal ensembling, every chunk covering ``now`` contributes its action,
  weighted ``w_i = exp(-m·i)`` with ``i = 0`` the oldest chunk (m = ``ensemble_decay``);
- ``PREFIX``: the newest chunk wins, and there is no jump because the policy was asked to *continue*
  the old chunk — :meth:`ChunkScheduler.prefix_for` gives the runner the actions of the current plan
  that will already have been executed while the new chunk is inferred, which DFMP clamps in token
  space during its Euler steps (inpainting). Only for a policy that supports it (``SUPPORTS_PREFIX``).

:func:`resolve_switch` picks the mode that runs: the one asked for, or by default ``PREFIX`` for a
policy that can continue a plan (DFMP) and ``REPLACE`` for one that cannot (diffusion, IMLE) or does so only
when asked (flow: its real-time-chunking inpainting, compared in the paper bench's ``continuation`` study);
``PREFIX`` asked of a policy that cannot is refused.

With ``blend_steps`` > 0 (``REPLACE`` and ``PREFIX``) a switch eases out of the path being executed: at the first
output of a new chunk the scheduler keeps the last output ``y`` (at ``t_prev``) and its velocity ``v``, and outputs
``w(s)·(y + v·(t - t_prev)) + (1 - w(s))·b(t)``, ``w(s) = (1 + cos(π s)) / 2``, ``s = (t - t_prev) / (blend_steps·dt)``
clamped to [0, 1], ``b`` the new chunk: the command continues the executed motion (position and velocity) and hands
over to the new plan within ``blend_steps``, after which it is the chunk's exactly. A step in ``b`` (a chunk of another
mode, the seam between a DFMP chunk's clamped prefix and its first free row, a quantization step) is spread over the
ramp instead of reaching the robot in one tick.

A chunk covers ``[time_of(0), time_of(T - 1) + dt_ns)``; inside it the action is interpolated
linearly between the two actions that bracket ``now`` (``interpolate=True``) or held from the
latest one at or before ``now``. Past the end of every chunk the output is ``STALE`` with no action.
The scheduler is a plain object: no clock, no threads (the controller serialises access).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from enum import Enum, StrEnum
from typing import NamedTuple

import numpy as np

from dfmp.deploy.errors import DeployError
from dfmp.messages import ActionChunk


class SwitchMode(StrEnum):
    """How the scheduler moves from one chunk to the next (see the module docstring)."""

    REPLACE = "replace"
    ENSEMBLE = "ensemble"
    PREFIX = "prefix"


AUTO = "auto"
"""The switch-mode request meaning "what the policy supports best" (see :func:`resolve_switch`)."""


def resolve_switch(requested: SwitchMode | str | None, supports_prefix: bool, policy: str = "this",
                   auto_prefix: bool | None = None) -> SwitchMode:
    """The switching mode in effect for a policy.

    Args:
        requested: a :class:`SwitchMode` (or its value), or None / ``"auto"``: ``PREFIX`` when the policy
            supports it (and ``auto_prefix``), else ``REPLACE``.
        supports_prefix: whether the policy can continue a plan (``Predictor.supports_prefix``).
        policy: the policy's name, for the error message.
        auto_prefix: whether ``auto`` picks ``PREFIX`` for a policy that supports it (None: yes; the flow
            baseline's inpainting is there to be compared, ``Policy.PREFIX_BY_DEFAULT``, and it deploys with replace).

    Raises:
        DeployError: an unknown mode, or ``PREFIX`` for a policy that cannot continue a plan.
    """
    if requested is None or requested == AUTO:
        return SwitchMode.PREFIX if supports_prefix and auto_prefix is not False else SwitchMode.REPLACE
    try:
        mode = SwitchMode(requested)
    except ValueError:
        raise DeployError(f"unknown switch mode {requested!r}; allowed: {[AUTO, *(m.value for m in SwitchMode)]}") from None
    if mode is SwitchMode.PREFIX and not supports_prefix:
        raise DeployError(f"the {policy} policy cannot continue a plan, so prefix switching is not available; "
                          f"use --switch replace or ensemble (auto picks replace)")
    return mode


def request_period_steps(T_a: int, T_p: int, start_offset: int, delay_ns: int, margin_ns: int, dt_ns: int) -> int:
    """Control steps between the observations two successive chunks answer: ``T_a``, or fewer when the next
    chunk would otherwise land after the current one runs out.

    A chunk answering the observation at ``s`` plans the steps up to ``s + (T_p - 1 + start_offset)·dt``;
    the next one, asked ``r`` steps later, lands ``delay`` after its observation (observation age at the
    request + inference + transport) and must land a step before that plan ends:
    ``r·dt + delay + margin <= (T_p - 1 + start_offset)·dt``. With the paper's windows (T_p 16, T_o 2,
    T_a 8) and a 10 ms margin that is ``r = 8`` up to a ~190 ms delay and one step less per 33 ms beyond
    (a camera policy beside the sim on a 2-core CPU answers in ~220 ms). At least 1. The live policy node
    (``dfmp.deploy.nodes.PolicyService``, measured delay) and lock-step eval (``latency_steps``) both ask by it.
    """
    spare = T_p - 1 + start_offset - -(-(delay_ns + margin_ns) // dt_ns)  # - ceil((delay + margin) / dt)
    return max(1, min(int(T_a), int(spare)))


class ScheduleStatus(Enum):
    """What :meth:`ChunkScheduler.action_at` found."""

    OK = "ok"  # an action for now
    STALE = "stale"  # chunks were received, but every one of them ends before now
    NO_CHUNK = "no_chunk"  # nothing received yet


@dataclass(frozen=True)
class SchedulerConfig:
    """Scheduler settings.

    Attributes:
        mode: chunk switching, see :class:`SwitchMode`.
        ensemble_decay: ACT's ``m`` in ``w_i = exp(-m·i)`` (per chunk, oldest ``i = 0``), >= 0.
        max_chunks: chunks kept (older ones are dropped first), >= 1.
        interpolate: interpolate linearly between the actions bracketing ``now`` (else hold the last one).
        blend_steps: control steps over which the command hands over from the executed motion to a new chunk
            (module docstring; 0: switch at once; not used by ``ENSEMBLE``), >= 0.
    """

    mode: SwitchMode = SwitchMode.PREFIX
    ensemble_decay: float = 0.01
    max_chunks: int = 8
    interpolate: bool = True
    blend_steps: int = 0

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "mode", SwitchMode(self.mode))
        except ValueError:
            raise DeployError(f"unknown switch mode {self.mode!r}; allowed: {[m.value for m in SwitchMode]}") from None
        if not (np.isfinite(self.ensemble_decay) and self.ensemble_decay >= 0):
            raise DeployError(f"ensemble_decay must be a finite number >= 0, got {self.ensemble_decay!r}")
        if not (isinstance(self.max_chunks, int) and self.max_chunks >= 1):
            raise DeployError(f"max_chunks must be an int >= 1, got {self.max_chunks!r}")
        if not (isinstance(self.blend_steps, int) and not isinstance(self.blend_steps, bool) and self.blend_steps >= 0):
            raise DeployError(f"blend_steps must be an int >= 0 control steps, got {self.blend_steps!r}")


@dataclass(frozen=True, eq=False)
class SchedulerOutput:
    """The scheduler's answer for one instant.

    Attributes:
        status: OK, STALE or NO_CHUNK.
        action: (D,) action for ``now`` in robot units (None unless OK).
        chunk_seq: seq of the (newest) chunk the action comes from (-1 if none).
        index: fractional index of ``now`` in that chunk (``(now - time_of(0)) / dt``; -1 if none).
        age_ns: ``now - chunk.stamp_ns`` of that chunk: how old the observation it answers is [ns].
        new_chunk: this is the first output taken from that chunk.
        n_chunks: chunks that contributed (> 1 only when ensembling).
    """

    status: ScheduleStatus
    action: np.ndarray | None
    chunk_seq: int = -1
    index: float = -1.0
    age_ns: int = 0
    new_chunk: bool = False
    n_chunks: int = 0


@dataclass(frozen=True, eq=False)
class Prefix:
    """Actions of the current plan on a new chunk's time grid, for prefix-conditioned sampling.

    Attributes:
        actions: (T, D) float32 in robot units; rows past ``known_steps`` repeat the last known row
            (or are zero when nothing is known) and must not be clamped.
        mask: (T,) bool, True for the rows ``[0, known_steps)``.
        known_steps: number of leading rows that will already have been executed.
    """

    actions: np.ndarray
    mask: np.ndarray
    known_steps: int


class _Blend(NamedTuple):
    """A switch blend in progress (module docstring): chunk ``seq`` eases out of the last output ``y`` (at ``t0_ns``,
    velocity ``v`` per ns) over ``span_ns``."""

    seq: int
    t0_ns: int
    span_ns: int
    y: np.ndarray
    v: np.ndarray


def _value(chunk: ActionChunk, t_ns: int, interpolate: bool) -> tuple[np.ndarray, float] | None:
    """(action (D,) float64, fractional index) of ``chunk`` at ``t_ns``, or None when not covered."""
    a = chunk.actions
    u = (t_ns - chunk.time_of(0)) / chunk.dt_ns
    if u < 0.0 or u >= a.shape[0]:
        return None
    i = int(np.floor(u))
    if not interpolate or i >= a.shape[0] - 1:
        return a[i].astype(np.float64), u
    f = u - i
    return (1.0 - f) * a[i].astype(np.float64) + f * a[i + 1].astype(np.float64), u


class ChunkScheduler:
    """Keeps the newest chunks and answers ``action_at(now_ns)`` (see the module docstring).

    Args:
        config: settings; defaults (PREFIX mode, interpolation) when None.
        action_dim: D, when known in advance; otherwise fixed by the first accepted chunk.
    """

    def __init__(self, config: SchedulerConfig | None = None, action_dim: int | None = None) -> None:
        self.config = config if config is not None else SchedulerConfig()
        if action_dim is not None and action_dim < 1:
            raise DeployError(f"action_dim must be >= 1, got {action_dim}")
        self.action_dim = action_dim
        self._chunks: list[ActionChunk] = []  # sorted by stamp_ns, oldest first
        self._last_seq_out: int | None = None
        self._newest_stamp_ns: int | None = None
        self._last_out: tuple[int, np.ndarray, np.ndarray] | None = None  # (t_ns, action, velocity per ns) of the last OK output
        self._blend: _Blend | None = None
        self.counters: Counter[str] = Counter()

    # ------------------------------------------------------------------ input

    def add(self, chunk: ActionChunk) -> bool:
        """Take a chunk; returns False (and counts why) when it is refused.

        Refused: a different action dimension (``wrong_dim``), NaN/Inf anywhere (``nonfinite``), an
        empty chunk (``empty``), or one answering an older observation than the newest kept (``out_of_order``).
        """
        a = chunk.actions
        if a.shape[0] == 0:
            self.counters["empty"] += 1
            return False
        if self.action_dim is not None and a.shape[1] != self.action_dim:
            self.counters["wrong_dim"] += 1
            return False
        if not np.all(np.isfinite(a)):
            self.counters["nonfinite"] += 1
            return False
        if self._newest_stamp_ns is not None and chunk.stamp_ns < self._newest_stamp_ns:
            self.counters["out_of_order"] += 1
            return False
        self.action_dim = a.shape[1]
        self._newest_stamp_ns = chunk.stamp_ns
        self._chunks.append(chunk)
        if len(self._chunks) > self.config.max_chunks:
            del self._chunks[: len(self._chunks) - self.config.max_chunks]
        self.counters["accepted"] += 1
        return True

    def clear(self) -> None:
        """Forget every chunk (a new episode); counters are kept."""
        self._chunks.clear()
        self._last_seq_out = None
        self._newest_stamp_ns = None
        self._last_out = None
        self._blend = None

    @property
    def newest(self) -> ActionChunk | None:
        return self._chunks[-1] if self._chunks else None

    @property
    def ever_received(self) -> bool:
        return self._newest_stamp_ns is not None

    # ------------------------------------------------------------------ output

    def _plan(self, t_ns: int) -> tuple[np.ndarray, ActionChunk, float, int] | None:
        """(action, newest contributing chunk, its index, n) of the plan at ``t_ns`` without side effects."""
        interp = self.config.interpolate
        if self.config.mode is SwitchMode.ENSEMBLE:
            vals, chunks, idx = [], [], []
            for c in self._chunks:  # oldest first: ACT's w_0 belongs to the oldest prediction
                v = _value(c, t_ns, interp)
                if v is not None:
                    vals.append(v[0])
                    chunks.append(c)
                    idx.append(v[1])
            if not vals:
                return None
            w = np.exp(-self.config.ensemble_decay * np.arange(len(vals)))
            w /= w.sum()
            return np.einsum("k,kd->d", w, np.stack(vals)), chunks[-1], idx[-1], len(vals)
        for c in reversed(self._chunks):
            v = _value(c, t_ns, interp)
            if v is not None:
                return v[0] + self._blend_offset(c.seq, t_ns, v[0]), c, v[1], 1
        return None

    def _blend_offset(self, seq: int, t_ns: int, value: np.ndarray) -> np.ndarray | float:
        """``w(s)·(e(t) - b(t))`` of the switch blend (module docstring) for chunk ``seq``'s value ``b(t)`` at ``t_ns``."""
        b = self._blend
        if b is None or b.seq != seq:
            return 0.0
        s = min(max((t_ns - b.t0_ns) / b.span_ns, 0.0), 1.0)
        return 0.5 * (1.0 + np.cos(np.pi * s)) * (b.y + b.v * (t_ns - b.t0_ns) - value)

    def _start_blend(self, chunk: ActionChunk, now_ns: int) -> None:
        """At the first output of ``chunk``: the last output and its velocity, to ease from (none after a gap of
        more than two steps: the robot was held, there is no motion to continue)."""
        self._blend = None
        if self.config.blend_steps == 0 or self.config.mode is SwitchMode.ENSEMBLE or self._last_out is None:
            return
        t0, y0, v = self._last_out
        if now_ns - t0 > 2 * chunk.dt_ns:
            return
        self._blend = _Blend(chunk.seq, t0, self.config.blend_steps * chunk.dt_ns, y0, v)

    def action_at(self, now_ns: int) -> SchedulerOutput:
        """The action for ``now_ns`` [ns]; drops chunks that ended before it."""
        self._chunks = [c for c in self._chunks if c.time_of(c.actions.shape[0]) > now_ns]
        got = self._plan(now_ns)
        if got is None:
            status = ScheduleStatus.STALE if self.ever_received else ScheduleStatus.NO_CHUNK
            return SchedulerOutput(status, None)
        action, chunk, index, n = got
        new = chunk.seq != self._last_seq_out
        if new and n == 1:
            self._start_blend(chunk, now_ns)
            action = action + self._blend_offset(chunk.seq, now_ns, action)  # `got` had none: the blend starts now
        self._last_seq_out = chunk.seq
        if self._last_out is not None and now_ns > self._last_out[0]:
            velocity = (action - self._last_out[1]) / (now_ns - self._last_out[0])  # per ns
        else:
            velocity = np.zeros_like(action)
        self._last_out = (now_ns, action, velocity)
        return SchedulerOutput(ScheduleStatus.OK, action, chunk.seq, index, now_ns - chunk.stamp_ns, new, n)

    def prefix_for(self, first_ns: int, dt_ns: int, length: int, until_ns: int) -> Prefix:
        """The current plan on a new chunk's grid ``first_ns + i·dt_ns``, i < ``length``.

        Rows whose time is at or before ``until_ns`` (the time the new chunk will be ready) and that
        the current plan covers form the known prefix; it stops at the first row that is not both.

        Args:
            first_ns: time of the new chunk's action 0 [ns] (``stamp_ns + start_offset·dt_ns``).
            dt_ns: action spacing [ns], > 0.
            length: T_p, rows of the new chunk.
            until_ns: when the new chunk is expected to take over [ns].
        """
        if dt_ns <= 0 or length < 1:
            raise DeployError(f"prefix_for needs dt_ns > 0 and length >= 1, got dt_ns={dt_ns}, length={length}")
        d = self.action_dim or 0
        actions = np.zeros((length, d), dtype=np.float32)
        known = 0
        for i in range(length):
            t = first_ns + i * dt_ns
            if t > until_ns:
                break
            got = self._plan(t)
            if got is None:
                break
            actions[i] = got[0]
            known = i + 1
        if known:
            actions[known:] = actions[known - 1]
        mask = np.zeros(length, dtype=bool)
        mask[:known] = True
        return Prefix(actions, mask, known)

    def __repr__(self) -> str:
        return f"ChunkScheduler({self.config.mode.value}, chunks={len(self._chunks)}, counters={dict(self.counters)})"
