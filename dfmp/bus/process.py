"""Node processes: always started with ``spawn`` (a forked child that opens a Zenoh session hangs)."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
from collections.abc import Callable
from multiprocessing.process import BaseProcess
from typing import Any

from dfmp.errors import DfmpError

_CTX = mp.get_context("spawn")
EXIT_INTERRUPTED = 130
"""A child's exit code when SIGINT interrupted it outside a node's handler (the shell's 128 + SIGINT)."""


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent_pid: int) -> None:
    """Ask the kernel for SIGTERM when the parent goes (Linux ``prctl(PR_SET_PDEATHSIG)``); exit now if it
    is already gone. Elsewhere (no prctl) the child relies on its own shutdown paths."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)  # the running interpreter's symbols include libc's prctl
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


def _child_main(parent_pid: int, target: Callable[..., Any], args: tuple, kwargs: dict) -> None:
    _die_with_parent(parent_pid)
    try:
        target(*args, **kwargs)
    except DfmpError as e:  # refused on purpose (bad config, robot already served): one line, no traceback
        print(f"error: {e}", file=sys.stderr, flush=True)
        sys.exit(2)
    except KeyboardInterrupt:  # Ctrl-C reached the whole process group before a node handled it: no traceback
        sys.exit(EXIT_INTERRUPTED)


def spawn_process(target: Callable[..., Any], *args: Any, name: str | None = None, **kwargs: Any) -> BaseProcess:
    """Start ``target(*args, **kwargs)`` in a fresh interpreter (spawn). ``target`` must be importable.

    The child gets SIGTERM when this process dies, even by SIGKILL (``PR_SET_PDEATHSIG``), so no node
    keeps driving a robot after the command that started it is gone; a robot node then holds.
    ``p.entry_point`` names ``target`` (``module.qualname``).
    """
    p = _CTX.Process(target=_child_main, args=(os.getpid(), target, args, kwargs), name=name, daemon=False)
    p.entry_point = f"{target.__module__}.{target.__qualname__}"  # what runs there (the Process forgets its target)
    p.start()
    return p


def wait_ready(processes: dict[str, BaseProcess], events: dict[str, Any], timeout_s: float,
               error: type[Exception] = RuntimeError) -> None:
    """Wait until every process set its ready event; raise ``error`` naming the first one that exited
    (with its exit code) or was not ready within ``timeout_s`` [s] in all."""
    import time

    deadline = time.monotonic() + timeout_s
    for name, p in processes.items():
        while not events[name].wait(0.2):
            if not p.is_alive():
                raise error(f"the {name} process exited with code {p.exitcode} before it was ready (its error is printed above)")
            if time.monotonic() > deadline:
                raise error(f"the {name} process was not ready within {timeout_s:.0f} s")


def stop_process(p: BaseProcess, timeout_s: float = 3.0) -> int | None:
    """SIGTERM, wait ``timeout_s``, then SIGKILL. Returns the exit code."""
    return stop_processes([p], timeout_s)[0]


def stop_processes(procs: list[BaseProcess], timeout_s: float = 10.0) -> list[int | None]:
    """Stop peers together: SIGTERM to all, wait until ``timeout_s`` [s] has passed in all, then SIGKILL
    the ones still alive. Returns the exit codes in the order given. (:func:`stop_process` one after the
    other gives each its own wait; use it where the order matters, as deploy's robot-last shutdown.)"""
    import time

    for p in procs:
        if p.is_alive() and p.pid is not None:
            os.kill(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            p.kill()
            p.join(2.0)
    return [p.exitcode for p in procs]


def event() -> Any:
    """A spawn-context Event (to tell a parent a child is ready)."""
    return _CTX.Event()


def queue() -> Any:
    return _CTX.Queue()
