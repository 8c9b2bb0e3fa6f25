"""A latest-target worker thread for gripper APIs whose calls block (libfranka ``move``, Robotiq socket).

The servo loop must never wait on a gripper: it calls :meth:`GripperWorker.set` with the newest
command in [0, 1] at its own rate; the worker thread sends a command only when the target moved
by more than ``deadband`` since the last one sent, or when it reached fully open (0) or fully
closed (1) (so a closing ramp always ends at 1, even when the last call it sent was within the
deadband of it), and always sends the newest (older targets are dropped, never queued).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger("dfmp.robots")


class GripperWorker:
    """Runs ``send(command)`` on its own thread for the newest gripper command in [0, 1].

    Args:
        send: the blocking call that moves the gripper to a command in [0, 1].
        deadband: smallest change of command that is worth a new call.
        name: thread name.
    """

    def __init__(self, send: Callable[[float], None], deadband: float = 0.02, name: str = "gripper") -> None:
        self._send = send
        self._deadband = float(deadband)
        self._cv = threading.Condition()
        self._target: float | None = None
        self._sent: float | None = None
        self._stop = False
        self.calls = 0
        self.errors: list[BaseException] = []
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _worth_sending(self, command: float) -> bool:
        if self._sent is None:
            return True
        if command <= 0.0 or command >= 1.0:
            return command != self._sent
        return abs(command - self._sent) >= self._deadband

    def set(self, command: float) -> None:
        """Ask for ``command`` in [0, 1]; returns at once."""
        command = min(max(float(command), 0.0), 1.0)
        with self._cv:
            if self._target is None and not self._worth_sending(command):
                return
            self._target = float(command)
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._target is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                target, self._target = self._target, None
            if not self._worth_sending(target):
                continue
            try:
                self._send(target)
                self._sent = target
                self.calls += 1
            except Exception as e:  # a gripper fault must not take the arm down
                self.errors.append(e)
                log.warning("gripper command %.3f failed: %s", target, e)

    def close(self, timeout_s: float = 2.0) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout_s)
