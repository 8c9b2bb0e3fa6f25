"""Node processes: always started with ``spawn`` (a forked child that opens a Zenoh session hangs)."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from collections.abc import Callable
from multiprocessing.process import BaseProcess
from typing import Any

_CTX = mp.get_context("spawn")


def spawn_process(target: Callable[..., Any], *args: Any, name: str | None = None, **kwargs: Any) -> BaseProcess:
    """Start ``target(*args, **kwargs)`` in a fresh interpreter (spawn). ``target`` must be importable."""
    p = _CTX.Process(target=target, args=args, kwargs=kwargs, name=name, daemon=False)
    p.start()
    return p


def stop_process(p: BaseProcess, timeout_s: float = 3.0) -> int | None:
    """SIGTERM, wait ``timeout_s``, then SIGKILL. Returns the exit code."""
    if p.is_alive() and p.pid is not None:
        os.kill(p.pid, signal.SIGTERM)
        p.join(timeout_s)
    if p.is_alive():
        p.kill()
        p.join(2.0)
    return p.exitcode


def event() -> Any:
    """A spawn-context Event (to tell a parent a child is ready)."""
    return _CTX.Event()


def queue() -> Any:
    return _CTX.Queue()
