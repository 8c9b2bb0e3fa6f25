"""A drift-free rate loop that reports what every cycle cost (the shape of ruckig's ``update``).

Tick ``k`` is due at ``t0 + k·period``; a late cycle does not push later ticks back. When a
cycle overruns by more than a whole period the missed ticks are skipped (and counted), so the loop
never bursts to catch up.

    loop = RateLoop(30.0)               # 30 Hz on the wall clock
    while running:
        report = loop.sleep()           # -> CycleReport(index, lateness_ns, overrun, skipped)
        ...
    loop.stats()                        # -> RateStats(cycles, overruns, jitter p50/p99 [ms], ...)

:class:`RateDivider` derives a slower rate (a 30 fps camera) from a fast loop's cycle count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dfmp.clock import NS_PER_S, Clock, WallClock

_JITTER_WINDOW = 100_000  # cycles kept for percentile statistics


@dataclass(frozen=True)
class CycleReport:
    """What one ``sleep()`` did.

    Attributes:
        index: tick number, starting at 0.
        due_ns: the time this tick was due [ns].
        lateness_ns: how late the loop woke relative to ``due_ns`` [ns] (>= 0 on a wall clock).
        overrun: the previous cycle's work ran past this tick's due time.
        skipped: ticks skipped because work ran over by more than a period.
    """

    index: int
    due_ns: int
    lateness_ns: int
    overrun: bool
    skipped: int


@dataclass(frozen=True)
class RateStats:
    """Summary of a loop's timing. Jitter is wake-up lateness relative to the due time."""

    hz: float
    cycles: int
    overruns: int
    skipped: int
    jitter_p50_ms: float
    jitter_p99_ms: float
    jitter_max_ms: float

    def __str__(self) -> str:
        return (
            f"{self.hz:g} Hz: {self.cycles} cycles, {self.overruns} overruns, {self.skipped} skipped, "
            f"jitter p50 {self.jitter_p50_ms:.3f} ms, p99 {self.jitter_p99_ms:.3f} ms, max {self.jitter_max_ms:.3f} ms"
        )


class RateLoop:
    """Paces a loop at ``hz`` on ``clock``.

    Args:
        hz: loop frequency [Hz], > 0.
        clock: time source; :class:`~dfmp.clock.WallClock` by default.
    """

    def __init__(self, hz: float, clock: Clock | None = None) -> None:
        if not hz > 0:
            raise ValueError(f"hz must be > 0, got {hz!r}")
        self.hz = float(hz)
        self.period_ns = int(round(NS_PER_S / self.hz))
        self.clock: Clock = clock if clock is not None else WallClock()
        self.spin_ns = min(1_500_000, self.period_ns // 8)  # busy-wait share of a period ≤ 12.5 %
        self._t0_ns: int | None = None
        self._k = 0
        self._overruns = 0
        self._skipped = 0
        self._lateness = np.zeros(_JITTER_WINDOW, dtype=np.int64)
        self._n = 0

    @property
    def dt_s(self) -> float:
        """Period [s]."""
        return self.period_ns / NS_PER_S

    def reset(self) -> None:
        """Start a new schedule at the next ``sleep()``; statistics are kept."""
        self._t0_ns = None
        self._k = 0

    def next_due_ns(self) -> int:
        """When the next tick is due [ns] (now, if the loop has not started)."""
        if self._t0_ns is None:
            return self.clock.now_ns()
        return self._t0_ns + self._k * self.period_ns

    def remaining_s(self) -> float:
        """Time left until the next tick [s]; negative when already late."""
        return (self.next_due_ns() - self.clock.now_ns()) / NS_PER_S

    def sleep(self) -> CycleReport:
        """Wait for the next tick and report on it. The first call returns at once (tick 0)."""
        now = self.clock.now_ns()
        if self._t0_ns is None:
            self._t0_ns = now
            self._k = 1
            return CycleReport(index=0, due_ns=now, lateness_ns=0, overrun=False, skipped=0)
        due = self._t0_ns + self._k * self.period_ns
        overrun = now > due
        skipped = 0
        if overrun:
            self._overruns += 1
            behind = (now - due) // self.period_ns
            if behind > 0:  # more than a whole period late: skip the missed ticks, do not burst
                skipped = int(behind)
                self._skipped += skipped
                self._k += skipped
                due = self._t0_ns + self._k * self.period_ns
        else:
            self.clock.sleep_until_ns(due, self.spin_ns)
        woke = self.clock.now_ns()
        lateness = max(0, woke - due)
        if not overrun:
            self._lateness[self._n % _JITTER_WINDOW] = lateness
            self._n += 1
        index = self._k
        self._k += 1
        return CycleReport(index=index, due_ns=due, lateness_ns=lateness, overrun=overrun, skipped=skipped)

    def stats(self) -> RateStats:
        """Jitter percentiles over the last 100 000 on-time cycles, and the overrun counts."""
        n = min(self._n, _JITTER_WINDOW)
        lat = self._lateness[:n] / 1e6
        p50, p99, mx = (float(np.percentile(lat, 50)), float(np.percentile(lat, 99)), float(lat.max())) if n else (0.0, 0.0, 0.0)
        return RateStats(
            hz=self.hz,
            cycles=self._k,
            overruns=self._overruns,
            skipped=self._skipped,
            jitter_p50_ms=p50,
            jitter_p99_ms=p99,
            jitter_max_ms=mx,
        )

    def __repr__(self) -> str:
        return f"RateLoop(hz={self.hz:g}, clock={self.clock!r}, cycles={self._k}, overruns={self._overruns})"


class RateDivider:
    """Fires at ``hz`` on average from a cycle count at ``rate_hz``: on every cycle where floor(k·hz / rate_hz)
    changes (intervals of 16 and 17 cycles for 30 of 500 Hz). A rounded period, round(rate_hz / hz) = 17, would
    give 500 / 17 = 29.4 Hz. Tolerates skipped counts (the sim node's catch-up cycles)."""

    def __init__(self, hz: float, rate_hz: float) -> None:
        self.hz, self.rate_hz, self._last = float(hz), float(rate_hz), -1

    def due(self, k: int) -> bool:
        """Whether a tick is due at cycle count ``k`` (non-decreasing)."""
        if self.hz <= 0:
            return False
        n = int(k * self.hz // self.rate_hz)
        fire, self._last = n != self._last, n
        return fire
