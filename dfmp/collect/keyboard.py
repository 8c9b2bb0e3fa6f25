"""Single-key terminal control of a live collection (n keep, d discard, q stop) when stdin is a TTY."""

from __future__ import annotations

import sys
import threading


class KeyReader:
    """Reads single keys (cbreak mode) on a daemon thread while stdin is a TTY; otherwise reads nothing.

    Use as a context manager: the terminal mode is restored on exit.
    """

    def __init__(self) -> None:
        self.pressed: list[str] = []
        self._old = None
        if sys.stdin.isatty():
            import termios
            import tty

            self._old = termios.tcgetattr(sys.stdin.fileno())
            tty.setcbreak(sys.stdin.fileno())
            threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        while True:
            ch = sys.stdin.read(1)
            if not ch:
                return
            self.pressed.append(ch.lower())

    def take(self) -> str | None:
        """The oldest key not yet taken, lower-cased, or None."""
        return self.pressed.pop(0) if self.pressed else None

    def close(self) -> None:
        if self._old is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._old)
            self._old = None

    def __enter__(self) -> KeyReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
