"""Wall clock and simulated clock behind one interface.

Every message stamp in dfmp is a ``stamp_ns`` read from a :class:`Clock`. Live nodes use
:class:`WallClock` (``time.time_ns``: comparable between processes and, under NTP/PTP, between
machines; it is also MCAP's ``log_time`` convention). Lock-step runs use :class:`SimClock`, whose
time only moves when the loop asks it to, so a run is deterministic and as fast as the CPU allows.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

NS_PER_S = 1_000_000_000


@runtime_checkable
class Clock(Protocol):
    """A source of time in integer nanoseconds."""

    def now_ns(self) -> int:
        """Current time [ns]."""
        ...

    def sleep_until_ns(self, t_ns: int, spin_ns: int | None = None) -> None:
        """Block (wall) or jump (sim) until ``now_ns() >= t_ns``; a wall clock busy-waits the last ``spin_ns``."""
        ...


class WallClock:
    """Real time: ``now_ns`` is ``time.time_ns()``.

    ``sleep_until_ns`` sleeps until ``spin_ns`` before the deadline and busy-waits the rest: the
    kernel's sleep overshoots by 0.1–2 ms on a loaded machine, the spin does not. The rate loop
    picks ``spin_ns`` per rate (1.5 ms at 30 Hz, 0.25 ms at 500 Hz) so the busy share stays ≤ 12.5 %.
    """

    spin_ns: int = 400_000

    def now_ns(self) -> int:
        return time.time_ns()

    def sleep_until_ns(self, t_ns: int, spin_ns: int | None = None) -> None:
        spin = self.spin_ns if spin_ns is None else spin_ns
        while True:
            remaining = t_ns - time.time_ns()
            if remaining <= 0:
                return
            if remaining > spin:
                time.sleep((remaining - spin) / NS_PER_S)

    def __repr__(self) -> str:
        return "WallClock()"


class SimClock:
    """Simulated time that starts at ``start_ns`` and moves only when told to."""

    def __init__(self, start_ns: int = 0) -> None:
        if start_ns < 0:
            raise ValueError(f"start_ns must be >= 0, got {start_ns}")
        self._t_ns = int(start_ns)

    def now_ns(self) -> int:
        return self._t_ns

    def sleep_until_ns(self, t_ns: int, spin_ns: int | None = None) -> None:
        if t_ns > self._t_ns:
            self._t_ns = int(t_ns)

    def advance_ns(self, dt_ns: int) -> int:
        """Move time forward by ``dt_ns`` [ns] (>= 0) and return the new time."""
        if dt_ns < 0:
            raise ValueError(f"time cannot go backwards: dt_ns={dt_ns}")
        self._t_ns += int(dt_ns)
        return self._t_ns

    def __repr__(self) -> str:
        return f"SimClock(t_ns={self._t_ns})"
