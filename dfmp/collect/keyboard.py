"""The terminal of a live collection: one reader of standard input, for episode keys and a leader's keys.

``dfmp collect`` owns its terminal (local or over ``ssh -t``). :class:`KeyReader` puts it in cbreak mode
(a key arrives without Enter and is not echoed; Ctrl-C still interrupts) and reads it on one thread:

    key typed ──▶ KeyDecoder ──▶ n / d / q  ──▶ take() -> "keep" | "discard" | "stop"   (EPISODE_KEYS)
                                 any other  ──▶ on_keys(text)   (the keyboard leader's node, over the bus)

So there is one reader of the terminal, never two fighting over it. :class:`KeyDecoder` drops escape
sequences whole (arrow and function keys: ``ESC [ D`` is not a ``d``) and control bytes. Where standard
input is not a terminal nothing is read (:func:`stdin_tty_fd` says which).
"""

from __future__ import annotations

import codecs
import logging
import os
import select
import sys
import threading
from collections import deque
from collections.abc import Callable

from dfmp.errors import DfmpError

__all__ = ["EPISODE_KEYS", "KeyDecoder", "KeyReader", "stdin_tty_fd"]

EPISODE_KEYS = {"n": "keep", "d": "discard", "q": "stop"}
"""The keys that end an episode (either case), and their verdicts; a leader that takes keys binds none of them."""

log = logging.getLogger("dfmp.collect.keyboard")


def stdin_tty_fd() -> int | None:
    """The file descriptor of standard input when it is a terminal, else None (a pipe, a file, none at all)."""
    try:
        fd = sys.stdin.fileno()
    except (AttributeError, ValueError, OSError):  # no stdin, a closed one, or a test runner's stand-in
        return None
    return fd if os.isatty(fd) else None


class KeyDecoder:
    """Bytes from a terminal -> the keys typed, one character each.

    UTF-8 is decoded incrementally (a character split across reads is kept whole). An escape sequence
    (``ESC [`` params final, ``ESC O`` final, ``ESC`` + one character for Alt) and control bytes other than
    space are dropped and counted in ``dropped``, also when a sequence is split across reads.
    """

    def __init__(self) -> None:
        self._utf8 = codecs.getincrementaldecoder("utf-8")(errors="replace")
        self._esc = ""  # the escape sequence read so far ("" outside one)
        self.dropped = 0

    def feed(self, data: bytes) -> str:
        """The keys in ``data`` (in order), as one string."""
        out: list[str] = []
        for ch in self._utf8.decode(data):
            if self._esc:
                self._esc += ch
                if self._esc_done():
                    self._esc = ""
                    self.dropped += 1
            elif ch == "\x1b":
                self._esc = ch
            elif ch < " " or ch == "\x7f":
                self.dropped += 1
            else:
                out.append(ch)
        return "".join(out)

    def _esc_done(self) -> bool:
        s = self._esc
        if len(s) < 2:
            return False
        if s[1] == "[":  # CSI: parameter and intermediate bytes (0x20-0x3f), then one final byte (0x40-0x7e)
            return len(s) > 2 and "\x40" <= s[-1] <= "\x7e"
        if s[1] == "O":  # SS3: one final byte (F1-F4, keypad arrows)
            return len(s) > 2
        return True  # Alt + a key


class KeyReader:
    """Reads the terminal on one thread (see the module docstring); without a terminal it reads nothing.

    Args:
        on_keys: called (on the reader thread) with each read's keys that are not episode keys; None drops
            them. A :class:`~dfmp.errors.DfmpError` it raises is logged and counted in ``forward_errors``.
        fd: the terminal (default standard input, when it is one).

    Use as a context manager: the reader stops and the terminal mode is restored on exit.
    """

    def __init__(self, on_keys: Callable[[str], None] | None = None, fd: int | None = None) -> None:
        self.fd = stdin_tty_fd() if fd is None else fd
        self.on_keys = on_keys
        self.decoder = KeyDecoder()
        self.verdicts: deque[str] = deque()
        self.forward_errors = 0
        self._old = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if self.fd is not None and os.isatty(self.fd):
            import termios
            import tty

            self._old = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)
            self._thread = threading.Thread(target=self._read, daemon=True, name="dfmp-keys")
            self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            if not select.select([self.fd], [], [], 0.1)[0]:
                continue
            try:
                data = os.read(self.fd, 256)
            except OSError:  # the terminal went away (an SSH session closed)
                return
            if not data:
                return
            other = []
            for key in self.decoder.feed(data):
                verdict = EPISODE_KEYS.get(key.lower())
                if verdict is not None:
                    self.verdicts.append(verdict)
                else:
                    other.append(key)
            if other and self.on_keys is not None:
                try:
                    self.on_keys("".join(other))
                except DfmpError as e:
                    self.forward_errors += 1
                    log.warning("keys %r not delivered (%d so far): %s", "".join(other), self.forward_errors, e)

    def take(self) -> str | None:
        """The oldest episode verdict typed and not yet taken (``keep``, ``discard``, ``stop``), or None."""
        return self.verdicts.popleft() if self.verdicts else None

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        if self._old is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._old)
            self._old = None

    def __enter__(self) -> KeyReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
