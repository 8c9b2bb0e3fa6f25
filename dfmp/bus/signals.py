"""Stopping on SIGINT/SIGTERM with no lock taken in the signal handler.

Python runs a signal handler on the main thread between two bytecodes, which may be inside
``threading.Event.wait`` while that thread holds the event's lock; ``Event.set()`` called from the
handler then waits for that lock for ever (a node hung on SIGTERM that way until SIGKILL, about one
stop in forty). :class:`StopSignal`'s handler only stores the signal number; :meth:`StopSignal.is_set`
and :meth:`StopSignal.wait` turn it into the event on the next look, and waits are sliced so a
waiting thread looks at least every :data:`POLL_S`.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from typing import Any

log = logging.getLogger("dfmp.bus")
POLL_S = 0.1
"""Slice [s] of :meth:`StopSignal.wait`: how late a waiting thread sees a signal (or a SIGTERM that the
kernel handed to another thread, whose Python handler runs only when the main thread next executes bytecode)."""
SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignal:
    """A stop flag set by :meth:`set` (any thread) or by SIGINT/SIGTERM once :meth:`install` ed.

    Args:
        who: named in the log line when a signal is first seen.
        event: the event to set (a caller's own, which other threads may set too); None: a new one.
    """

    def __init__(self, who: str = "process", event: threading.Event | None = None) -> None:
        self.who = who
        self.event = event if event is not None else threading.Event()
        self.signum = 0
        self._old: dict[int, Any] = {}

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.signum = signum  # a plain store: no lock, no logging, no I/O in a handler

    def install(self) -> bool:
        """Handle SIGINT/SIGTERM (only possible on the main thread); True when installed."""
        if threading.current_thread() is not threading.main_thread():
            return False
        for sig in SIGNALS:
            self._old[sig] = signal.signal(sig, self._on_signal)
        return True

    def restore(self) -> None:
        """Put back the handlers :meth:`install` replaced (a later signal then acts as before)."""
        for sig, old in self._old.items():
            try:
                signal.signal(sig, old)
            except (ValueError, TypeError):
                pass
        self._old.clear()

    def set(self) -> None:
        self.event.set()

    def is_set(self) -> bool:
        if self.signum and not self.event.is_set():
            log.info("%s: signal %d, stopping", self.who, self.signum)
            self.event.set()
        return self.event.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until set (True) or ``timeout_s`` [s] passes (False; None = no limit), in slices of :data:`POLL_S`."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self.is_set():
            left = POLL_S if deadline is None else deadline - time.monotonic()
            if left <= 0:
                return False
            self.event.wait(min(left, POLL_S))
        return True
