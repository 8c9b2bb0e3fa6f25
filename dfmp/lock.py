"""One writer per folder: an advisory ``fcntl.flock`` on ``.<name>.dfmp.lock`` beside the folder.

Every dfmp command that writes a dataset, an episode folder or a run folder holds
:class:`WriterLock` on it for as long as it writes. A second writer is refused with a
:class:`LockError` that names the holder (pid, command line, start time, read from the lock
file). The kernel drops the lock when the holding process dies, however it dies, so a dead
holder never blocks anyone; the lock file itself stays (removing it would let two writers lock
two different files of the same name). It sits beside the folder, not in it, so the folder holds
only what its format puts there and a refused or failed command creates no folder.

May import only the standard library and :mod:`dfmp.errors` (spine).
"""

from __future__ import annotations

import fcntl
import json
import os
import sys
import time
from pathlib import Path

from dfmp.errors import DfmpError


def lock_path(folder: str | Path) -> Path:
    """The lock file of ``folder``: ``<parent>/.<name>.dfmp.lock``."""
    f = Path(folder).absolute()
    return f.parent / f".{f.name}.dfmp.lock"


class LockError(DfmpError):
    """Another process is writing the folder; the message names it."""


class WriterLock:
    """Exclusive, non-blocking writer lock on a folder (its parent is created if missing).

    Args:
        folder: the folder written (a dataset ``.zarr``, an ``episodes`` folder, a run folder).
        what: a word for the messages ("dataset", "episode folder", "run folder").

    Use as a context manager or call :meth:`release`; the lock also goes when the object is
    garbage collected or the process ends.
    """

    def __init__(self, folder: str | Path, what: str = "folder") -> None:
        self._fd: int | None = None
        self.folder = Path(folder)
        self.what = what
        try:
            self.path = lock_path(self.folder)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise LockError(f"cannot lock {what} {self.folder}: {e.strerror or e}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise LockError(f"{what} {self.folder} is being written by {holder}; wait for it to finish or stop it") from None
        self._fd = fd
        info = {"pid": os.getpid(), "command": " ".join(sys.argv) or sys.executable, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)

    def release(self) -> None:
        """Give the lock up (idempotent)."""
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> WriterLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    """``pid 123 (dfmp collect ...) since 2026-...`` from the lock file, or a fallback."""
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        return f"pid {info['pid']} ({info['command']}) since {info['started']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process (its lock file names no holder)"
