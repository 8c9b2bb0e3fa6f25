"""One commander at a time: the command lease of a robot node.

    dfmp/<rid>/lease                  queryable (robot node): JSON {"op": "acquire"|"release"|"status", ...}
    dfmp/<rid>/lease/holder/<id>      liveliness token (the commander): its lease goes with it

A commander (teleop bridge, deploy controller, replay) creates a :class:`CommandLease` instead of a
bare publisher::

    cmd = CommandLease(node, "ur5", holder="controller (deploy)")
    cmd.acquire()          # blocks until the robot answers; LeaseError names the holder if leased
    cmd.put(JointCommand(...))

The grant carries a secret token; every command the holder sends carries it as the Zenoh
attachment of the sample (the message bytes are unchanged, see docs/wire.md). The robot node's
:class:`LeaseTable` admits a command only with the current token: it renews the lease. The lease is
lost when no admitted command arrived within its timeout (another commander may then take it; if
none did, the former holder's next command takes it back) or when the holder's liveliness token
goes (its process died or closed its session). Refused commands are counted by reason:
``no_lease`` (no token, or a token never granted) and ``not_holder`` (someone else holds it).

E-stop: anyone may latch it; clearing takes the holder's token or the robot machine's local key, a
file only this user on this machine can read (``<runtime dir>/<rid>.estop-key``, written by the
robot node), which ``dfmp robot estop --clear`` sends; the reason is logged.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dfmp.bus import Node, keys
from dfmp.bus.local import ensure_private_dir, runtime_dir
from dfmp.messages import JointCommand
from dfmp.robots.errors import RobotError

log = logging.getLogger("dfmp.robots.lease")

REFUSALS = ("no_lease", "not_holder")


class LeaseError(RobotError):
    """The lease was refused (another commander holds it) or no robot node answered."""


def lease_key(robot_id: str) -> str:
    return f"{keys.ns(robot_id)}/lease"


def holder_key(robot_id: str, lease_id: str = "*") -> str:
    """Liveliness key of a lease holder (``*``: every holder of the robot)."""
    return f"{lease_key(robot_id)}/holder/{lease_id if lease_id == '*' else keys.check_id(lease_id, 'lease id')}"


def estop_key_file(robot_id: str, configured: Path | None = None) -> Path:
    """Where the robot node keeps its local e-stop clear key (this user's private runtime folder)."""
    return runtime_dir(configured) / f"{keys.check_id(robot_id)}.estop-key"


@dataclass
class Lease:
    holder: str
    lease_id: str
    token: str
    since_ns: int
    renewed_ns: int


@dataclass
class LeaseTable:
    """The robot side: who holds the lease, admission of commands, refusals by reason. Thread-safe.

    Args:
        timeout_s: a lease with no admitted command for this long [s] may be taken by another.
    """

    timeout_s: float = 2.0
    refused: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REFUSALS, 0))
    _lease: Lease | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        if not self.timeout_s > 0:
            raise RobotError(f"lease timeout must be > 0 s, got {self.timeout_s!r}")

    def _live(self, now_ns: int) -> Lease | None:
        ls = self._lease
        if ls is not None and now_ns - ls.renewed_ns <= self.timeout_s * 1e9:
            return ls
        return None

    def acquire(self, holder: str, lease_id: str, now_ns: int) -> str:
        """Grant the lease to ``holder`` and return its token; :class:`LeaseError` names the live holder."""
        with self._lock:
            live = self._live(now_ns)
            if live is not None and live.lease_id != lease_id:
                held = (now_ns - live.since_ns) / 1e9
                raise LeaseError(f"the robot is leased by {live.holder} (for {held:.0f} s); stop it first, "
                                 f"or wait until it stops commanding for {self.timeout_s:g} s")
            if live is not None:
                live.renewed_ns = now_ns
                return live.token
            self._lease = Lease(holder, lease_id, secrets.token_hex(16), now_ns, now_ns)
            log.info("lease granted to %s", holder)
            return self._lease.token

    def release(self, token: str) -> bool:
        with self._lock:
            if self._lease is not None and secrets.compare_digest(self._lease.token, token):
                log.info("lease released by %s", self._lease.holder)
                self._lease = None
                return True
            return False

    def holder_gone(self, lease_id: str) -> None:
        """The holder's liveliness token went: the lease goes with it."""
        with self._lock:
            if self._lease is not None and self._lease.lease_id == lease_id:
                log.warning("lease holder %s is gone; lease released", self._lease.holder)
                self._lease = None

    def admit(self, token: bytes | None, now_ns: int) -> bool:
        """True (and the lease renewed) for a command carrying the current token; else count why not."""
        with self._lock:
            ls = self._lease
            if ls is None or not token or not secrets.compare_digest(ls.token.encode(), bytes(token)):
                reason = "not_holder" if self._live(now_ns) is not None else "no_lease"
                self.refused[reason] += 1
                return False
            ls.renewed_ns = now_ns  # a lapsed lease nobody else took comes back with its holder's command
            return True

    def is_holder(self, token: str, now_ns: int) -> bool:
        with self._lock:
            live = self._live(now_ns)
            return live is not None and bool(token) and secrets.compare_digest(live.token, token)

    def status(self, now_ns: int) -> dict[str, Any]:
        with self._lock:
            live = self._live(now_ns)
            return {
                "holder": live.holder if live is not None else None,
                "held_s": round((now_ns - live.since_ns) / 1e9, 3) if live is not None else None,
                "timeout_s": self.timeout_s,
                "refused": dict(self.refused),
            }


def serve_lease(node: Node, robot_id: str, table: LeaseTable, now_ns: Callable[[], int] = time.monotonic_ns) -> None:
    """Serve ``table`` on ``dfmp/<rid>/lease`` and drop a holder's lease when its liveliness token goes.

    The robot node does this; so does a process that stands in for a robot (a benchmark, a test).
    Requests: ``{"op": "acquire", "holder", "lease_id"}`` -> ``{"token", "timeout_s"}`` (refused with an
    error reply naming the holder), ``{"op": "release", "token"}``, ``{"op": "status"}``.
    """

    def on_lease(payload: bytes) -> bytes:
        try:
            req = json.loads(payload or b"{}")
            op, holder, lease_id = req.get("op", "status"), str(req.get("holder", "?")), str(req.get("lease_id", ""))
        except (ValueError, AttributeError):
            raise RobotError("a lease request is a JSON object {op, holder, lease_id}") from None
        if op == "acquire":
            return json.dumps({"token": table.acquire(holder, lease_id, now_ns()), "timeout_s": table.timeout_s}).encode()
        if op == "release":
            return json.dumps({"released": table.release(str(req.get("token", "")))}).encode()
        if op == "status":
            return json.dumps(table.status(now_ns())).encode()
        raise RobotError(f"unknown lease op {op!r}; allowed: acquire, release, status")

    def on_holder(key: str, alive: bool) -> None:
        if not alive:
            table.holder_gone(key.rsplit("/", 1)[-1])

    node.queryable(lease_key(robot_id), on_lease)
    node.watch_liveliness(holder_key(robot_id), on_holder)


class CommandLease:
    """A commander's lease on one robot, and its command publisher.

    Args:
        node: the commander's open bus node.
        robot_id: the robot to command.
        holder: how ``dfmp robot status`` names the commander, e.g. ``"controller (deploy)"``.
    """

    def __init__(self, node: Node, robot_id: str, holder: str) -> None:
        self.node = node
        self.robot_id = keys.check_id(robot_id)
        self.holder = f"{holder} [pid {os.getpid()}]"
        self.lease_id = secrets.token_hex(8)
        self.token = ""
        self.dropped = 0  # commands not sent because no lease was held
        self.refusal = ""  # why the last acquire failed
        self._pub = node.publisher(keys.command(robot_id))
        node.liveliness_token(holder_key(robot_id, self.lease_id))
        self._acquiring = threading.Lock()
        self._state = threading.Lock()
        self._asking = False
        self._retry_at = 0.0

    @property
    def held(self) -> bool:
        return bool(self.token)

    def _ask(self, op: str, timeout_s: float, **extra: Any) -> dict[str, Any]:
        req = json.dumps({"op": op, "holder": self.holder, "lease_id": self.lease_id, **extra}).encode()
        return _query(self.node, self.robot_id, lease_key(self.robot_id), req, timeout_s)

    def acquire(self, timeout_s: float = 10.0) -> None:
        """Take the lease (waiting up to ``timeout_s`` [s] for the robot node to answer).

        Raises:
            LeaseError: another commander holds it (the message names it), or no robot node answered.
        """
        with self._acquiring:
            self.token = self._ask("acquire", timeout_s)["token"]
            self.refusal = ""

    def _acquire_in_background(self) -> None:
        """Ask for the lease on a worker thread: one at a time, and not again within 1 s of a refusal."""
        now = time.monotonic()
        with self._state:
            if self._asking or now < self._retry_at:
                return
            self._asking = True

        def run() -> None:
            try:
                self.acquire(timeout_s=2.0)
            except LeaseError as e:
                if str(e) != self.refusal:
                    log.warning("%s", e)
                self.refusal = str(e)
                self._retry_at = time.monotonic() + 1.0
            finally:
                with self._state:
                    self._asking = False

        threading.Thread(target=run, daemon=True, name="lease-acquire").start()

    def put(self, cmd: JointCommand) -> bool:
        """Send a command under the lease. Without one it is dropped (counted in :attr:`dropped`) and the
        lease is asked for in the background (never blocks: callers run on Zenoh's threads)."""
        if not self.token:
            self.dropped += 1
            self._acquire_in_background()
            return False
        self._pub.put(cmd, attachment=self.token.encode())
        return True

    def release(self) -> None:
        """Give the lease back (the robot may be commanded by another at once)."""
        if self.token:
            try:
                self._ask("release", 1.0, token=self.token)
            except LeaseError as e:
                log.debug("lease release: %s", e)
            self.token = ""

    def clear_estop(self, reason: str, timeout_s: float = 2.0) -> dict[str, Any]:
        """Release the robot's e-stop as the lease holder; ``reason`` is logged by the robot node."""
        return clear_estop(self.node, self.robot_id, reason, token=self.token, timeout_s=timeout_s)


def clear_estop(node: Node, robot_id: str, reason: str, token: str = "", local_key: str = "",
                timeout_s: float = 2.0) -> dict[str, Any]:
    """Ask robot ``robot_id`` to clear its e-stop with the holder's ``token`` or the machine's ``local_key``."""
    req = json.dumps({"verb": "clear", "reason": reason, "token": token, "key": local_key}).encode()
    return _query(node, robot_id, keys.estop(robot_id), req, timeout_s)


def _query(node: Node, robot_id: str, key: str, req: bytes, timeout_s: float) -> dict[str, Any]:
    """The robot node's JSON reply on ``key`` (:meth:`Node.ask`); every failure is a :class:`LeaseError`."""
    return node.ask(key, req, timeout_s, error=LeaseError, who=f"a robot node for {robot_id!r}")


def lease_status(node: Node, robot_id: str, timeout_s: float = 1.5) -> dict[str, Any] | None:
    """The robot's lease status, or None when no robot node answers within ``timeout_s`` [s]
    (:meth:`~dfmp.bus.Node.get_until`: a session that has just opened may not know the robot's queryable yet)."""
    got = node.get_until(lease_key(robot_id), json.dumps({"op": "status"}).encode(), timeout_s=timeout_s)
    return json.loads(got[0]) if got else None


def check_free(robot_id: str, bus: Any = None, timeout_s: float = 1.5) -> None:
    """Raise :class:`LeaseError` naming the holder when a robot node ``robot_id`` answers and is leased
    (``dfmp deploy`` calls it before it starts anything); no answer within ``timeout_s`` [s] is no robot node.
    (The robot node refuses a second commander either way: this is the early, clear message.)"""
    with Node("lease-check", kind="tool", robot_id=robot_id, config=bus, handle_signals=False, liveliness=False) as node:
        st = lease_status(node, robot_id, timeout_s)
    if st is not None and st.get("holder"):
        raise LeaseError(f"robot {robot_id} is already commanded by {st['holder']} (for {st['held_s']:.0f} s); "
                         "stop it first, or wait until it stops commanding")


class EstopKey:
    """The robot machine's local e-stop clear key: a random secret in this user's private runtime folder."""

    def __init__(self, robot_id: str, folder: Path | None = None) -> None:
        ensure_private_dir(runtime_dir(folder))
        self.path = estop_key_file(robot_id, folder)
        self.value = secrets.token_hex(16)
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(self.value)

    def matches(self, value: str) -> bool:
        return bool(value) and secrets.compare_digest(self.value, value)

    def remove(self) -> None:
        try:
            if self.path.read_text() == self.value:  # not a newer node's key
                self.path.unlink()
        except OSError:
            pass


def read_local_key(robot_id: str, folder: Path | None = None) -> str:
    """The local e-stop key of robot ``robot_id`` on this machine ('' when no robot node wrote one)."""
    try:
        return estop_key_file(robot_id, folder).read_text().strip()
    except OSError:
        return ""
