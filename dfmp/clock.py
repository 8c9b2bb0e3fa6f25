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

    def sleep_until_ns(self, t_ns: int) -> None:
        """Block (wall) or jump (sim) until ``now_ns() >= t_ns``."""
        ...


class WallClock:
    """Real time: ``now_ns`` is ``time.time_ns()``.

    ``sleep_until_ns`` sleeps until ~0.4 ms before the deadline and spins the rest, which keeps
    wake-up jitter well under 0.1 ms on a loaded Linux box at the cost of a short busy wait.
    """

    spin_ns: int = 400_000

    def now_ns(self) -> int:
        return time.time_ns()

    def sleep_until_ns(self, t_ns: int) -> None:
        while True:
            remaining = t_ns - time.time_ns()
            if remaining <= 0:
                return
            if remaining > self.spin_ns:
                time.sleep((remaining - self.spin_ns) / NS_PER_S)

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

    def sleep_until_ns(self, t_ns: int) -> None:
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
