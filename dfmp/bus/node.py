"""The node base: one Zenoh session, a liveliness token, typed publish/subscribe, RPC, counters,
and a shutdown that always undeclares and closes (a process that exits with a callback
subscriber still declared hangs in Zenoh's teardown).

    with Node("sim", kind="robot", robot_id="ur5") as node:
        pub = node.publisher(keys.state("ur5"))
        node.subscribe(keys.command("ur5"), JointCommand, on_command)
        while not node.stopping:
            pub.put(JointState(...))

Callbacks run on Zenoh's threads: keep them short (copy the message into a slot, return).
A malformed payload never reaches a callback: it is dropped and counted in ``node.counters``.

Exact keys only: Zenoh delivers a put on ``dfmp/*/command`` or ``dfmp/**`` to every subscriber of
``dfmp/ur5/command``. A subscription (or queryable) on a concrete key acts only on a sample (query)
whose key *equals* it; one on a wildcard (``dfmp/ur5/camera/*``) only on concrete keys it matches.
Anything else is dropped and counted by reason (``wrong_key``, ``wildcard_key``).
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from dfmp.bus import keys, local
from dfmp.bus.config import BusConfig
from dfmp.errors import DfmpError
from dfmp.messages import MessageError, decode, encode

log = logging.getLogger("dfmp.bus")
M = TypeVar("M")
SIGNAL_POLL_S = 0.1
"""Slice [s] of :meth:`Node.wait`: how late a SIGTERM handled on another thread can stop a waiting main thread."""


class NodeConflict(DfmpError):
    """Another node already serves this (robot id, kind) on the bus."""


class RpcError(RuntimeError):
    """A queryable answered with an error."""


@dataclass
class Counters:
    """What a node has done. Plain ints: increments from Zenoh threads are GIL-atomic enough for stats."""

    sent: int = 0
    received: int = 0
    malformed: int = 0
    wrong_key: int = 0  # a sample or query on a wildcard that covers the exact key subscribed
    wildcard_key: int = 0  # a wildcard sample or query on a wildcard subscription
    callback_errors: int = 0
    queries: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


def is_concrete(key: str) -> bool:
    """True when ``key`` has no wildcard chunk (``*``, ``**``, ``$*``)."""
    return "*" not in key


class Publisher:
    """A typed publisher: ``put(msg)`` encodes and sends, counting in the node's counters.

    With a ``display`` publisher (:meth:`Node.publisher` ``display_hz``), a message whose ``stamp_ns`` is at
    least ``display_gap_ns`` after the last copied one also goes out there, the same bytes, encoded once.
    """

    def __init__(self, node: Node, key: str, zpub: Any, display: Any = None, display_gap_ns: int = 0) -> None:
        self.key = key
        self._node = node
        self._pub = zpub
        self._display = display
        self._display_gap_ns = int(display_gap_ns)
        self._display_last_ns: int | None = None

    def put(self, msg: Any, attachment: bytes | None = None) -> None:
        """Encode and send ``msg``; ``attachment`` rides beside the payload (a command lease token)."""
        data = encode(msg)
        if attachment is None:
            self._pub.put(data)
        else:
            self._pub.put(data, attachment=bytes(attachment))
        self._node.counters.sent += 1
        if self._display is not None:
            stamp, last = int(msg.stamp_ns), self._display_last_ns
            if last is None or stamp - last >= self._display_gap_ns or stamp < last:  # stamp < last: the clock went back
                self._display_last_ns = stamp
                self._display.put(data)

    @property
    def has_subscribers(self) -> bool:
        """True while at least one subscriber on the bus matches this publisher's key (Zenoh's matching status)."""
        return bool(self._pub.matching_status.matching)


class Node:
    """A bus participant.

    Args:
        name: node name, unique per (robot_id, kind).
        kind: what it is: ``robot``, ``leader``, ``camera``, ``recorder``, ``policy``, ``controller``, ``tool``.
        robot_id: the robot namespace it belongs to.
        config: bus configuration; :meth:`BusConfig.from_env` when None.
        handle_signals: on SIGINT/SIGTERM set :attr:`stopping` (main thread only).
        liveliness: declare ``dfmp/<rid>/node/<kind>/<name>`` so ``dfmp nodes`` lists it.
        exclusive: refuse to open (:class:`NodeConflict`) while another node of the same ``kind`` serves
            ``robot_id`` on the bus: a robot has one robot node, whichever process (sim or driver) it is.
    """

    def __init__(
        self,
        name: str,
        kind: str,
        robot_id: str,
        config: BusConfig | None = None,
        handle_signals: bool = True,
        liveliness: bool = True,
        exclusive: bool = False,
    ) -> None:
        self.name = keys.check_id(name, "node name")
        self.kind = keys.check_id(kind, "node kind")
        self.robot_id = keys.check_id(robot_id)
        self.config = config if config is not None else BusConfig.from_env()
        self.counters = Counters()
        self._stop = threading.Event()
        self._handle_signals = handle_signals
        self._liveliness = liveliness
        self._exclusive = exclusive
        self._declared: list[Any] = []
        self._session: Any = None
        self._old_handlers: dict[int, Any] = {}
        self._local: local.LocalEndpoints | None = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> Node:
        import zenoh

        if self.config.local:
            self._local = local.reserve(self.config.runtime_dir)
        try:
            self._session = zenoh.open(self.config.to_zenoh(self._local))
        except BaseException:
            self.close()
            raise
        try:
            if self._exclusive:
                self._refuse_if_taken()
            if self._liveliness:
                key = keys.node(self.robot_id, self.kind, self.name)
                self._declared.append(self._session.liveliness().declare_token(key))
            if self._handle_signals and threading.current_thread() is threading.main_thread():
                for sig in (signal.SIGINT, signal.SIGTERM):
                    self._old_handlers[sig] = signal.signal(sig, self._on_signal)
        except BaseException:
            self.close()
            raise
        return self

    def _refuse_if_taken(self, timeout_s: float = 1.0) -> None:
        """Raise :class:`NodeConflict` when a ``kind`` node of this robot already holds a liveliness token."""
        for reply in self._session.liveliness().get(keys.nodes_of(self.robot_id, self.kind), timeout=timeout_s):
            if reply.ok is not None:
                other = str(reply.ok.key_expr)
                raise NodeConflict(
                    f"robot '{self.robot_id}' is already served on this bus by {other}: stop that process first "
                    f"(`dfmp nodes` lists the nodes), or give this robot another id"
                )

    def _on_signal(self, signum: int, frame: Any) -> None:
        log.info("%s/%s: signal %d, stopping", self.kind, self.name, signum)
        self._stop.set()

    def close(self) -> None:
        """Undeclare everything (newest first) and close the session. Safe to call twice."""
        self._stop.set()
        while self._declared:
            ent = self._declared.pop()
            try:
                ent.undeclare()
            except Exception as e:  # already gone
                log.debug("undeclare failed: %s", e)
        if self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None
        if self._local is not None:
            local.release(self._local)
            self._local = None
        for sig, old in self._old_handlers.items():
            try:
                signal.signal(sig, old)
            except (ValueError, TypeError):
                pass
        self._old_handlers.clear()

    def __enter__(self) -> Node:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> Any:
        if self._session is None:
            raise RuntimeError("node is not open (use `with Node(...) as node:`)")
        return self._session

    @property
    def stopping(self) -> bool:
        """True once SIGINT/SIGTERM arrived or :meth:`stop` was called."""
        return self._stop.is_set()

    def stop(self) -> None:
        self._stop.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until stopping (True) or the timeout passes (False).

        Waits in slices of :data:`SIGNAL_POLL_S`: a SIGTERM that the kernel hands to one of Zenoh's threads runs
        its Python handler only when the main thread next executes bytecode, and a main thread parked in one
        untimed ``Event.wait`` never did (the echo process of the bus self-test hung on 1 stop in 8 that way).
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._stop.is_set():
            left = SIGNAL_POLL_S if deadline is None else deadline - time.monotonic()
            if left <= 0:
                return False
            self._stop.wait(min(left, SIGNAL_POLL_S))
        return True

    # ------------------------------------------------------------------ pub/sub
    def publisher(self, key: str, express: bool = True, reliable: bool = False, block: bool = False,
                  display_hz: float = 0.0) -> Publisher:
        """Declare a publisher. ``express`` sends at once (no batching): lowest latency for small messages.

        Congestion control is DROP (Zenoh's default): a slow subscriber never blocks a control loop.
        ``block`` (implies ``reliable``): BLOCK instead, ``put`` waits while a subscriber's queue is full, so
        no sample is lost between processes; only for a thread that may wait (a camera's, never a control loop).
        ``display_hz`` > 0: also put about ``display_hz`` messages a second [Hz, by their stamps] on
        :func:`keys.display` of ``key``, best effort and DROP whatever ``block`` says: a viewer subscribes there, so a
        500 Hz stream never reaches it and a slow viewer never makes a camera wait.
        """
        import zenoh

        zpub = self.session.declare_publisher(
            key,
            express=express,
            reliability=zenoh.Reliability.RELIABLE if reliable or block else zenoh.Reliability.BEST_EFFORT,
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
        )
        self._declared.append(zpub)
        display = None
        if display_hz > 0:
            display = self.session.declare_publisher(keys.display(key), express=express,
                                                     reliability=zenoh.Reliability.BEST_EFFORT,
                                                     congestion_control=zenoh.CongestionControl.DROP)
            self._declared.append(display)
        return Publisher(self, key, zpub, display, int(keys.DISPLAY_GAP * 1e9 / display_hz) if display_hz > 0 else 0)

    def subscribe(self, key: str, msg_type: type[M] | None, callback: Callable[..., None],
                  with_attachment: bool = False) -> None:
        """Subscribe to ``key``; ``callback(msg)`` gets decoded messages of ``msg_type`` (any type if None),
        ``callback(msg, attachment)`` with ``with_attachment`` (bytes, or None when the sample has none).

        A sample whose key is not exactly ``key`` (see the module docstring), a malformed or a
        wrong-type payload is dropped and counted; an exception in the callback is logged and counted,
        never propagated into Zenoh.
        """
        exact = self._key_filter(key)

        def _cb(sample: Any) -> None:
            if not exact(str(sample.key_expr)):
                return
            payload = sample.payload.to_bytes()
            try:
                msg = decode(payload, expect=msg_type)
            except MessageError as e:
                self.counters.malformed += 1
                log.debug("dropped malformed payload on %s: %s", sample.key_expr, e)
                return
            self.counters.received += 1
            try:
                if with_attachment:
                    att = sample.attachment
                    callback(msg, att.to_bytes() if att is not None else None)
                else:
                    callback(msg)
            except Exception:
                self.counters.callback_errors += 1
                log.exception("callback on %s failed", key)

        self._declared.append(self.session.declare_subscriber(key, _cb))

    def subscribe_raw(self, key: str, callback: Callable[[str, bytes], None]) -> None:
        """Subscribe to raw payloads: ``callback(key, payload)``; exact keys only, as :meth:`subscribe`."""
        exact = self._key_filter(key)

        def _cb(sample: Any) -> None:
            if not exact(str(sample.key_expr)):
                return
            self.counters.received += 1
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:
                self.counters.callback_errors += 1
                log.exception("raw callback on %s failed", key)

        self._declared.append(self.session.declare_subscriber(key, _cb))

    def _key_filter(self, key: str) -> Callable[[str], bool]:
        """A predicate that counts and refuses a sample key that is not exactly ``key`` (or, for a
        wildcard subscription, not concrete)."""
        concrete = is_concrete(key)

        def exact(got: str) -> bool:
            if concrete and got != key:
                self.counters.wrong_key += 1
                log.debug("dropped a sample on %s (subscribed to exactly %s)", got, key)
                return False
            if not concrete and not is_concrete(got):
                self.counters.wildcard_key += 1
                log.debug("dropped a sample on the wildcard %s (subscribed to %s)", got, key)
                return False
            return True

        return exact

    # ------------------------------------------------------------------ RPC
    def queryable(self, key: str, handler: Callable[[bytes], bytes]) -> None:
        """Serve ``key``: ``handler(request_payload) -> reply_payload``. A handler exception becomes an error reply;
        a query on a wildcard that covers ``key`` (``dfmp/*/estop``) is refused and counted."""
        exact = self._key_filter(key)

        def _cb(query: Any) -> None:
            self.counters.queries += 1
            if not exact(str(query.key_expr)):
                query.reply_err(f"{key} answers only queries on its exact key, not {query.key_expr}".encode())
                return
            req = query.payload.to_bytes() if query.payload is not None else b""
            try:
                rep = handler(req)
            except Exception as e:
                self.counters.callback_errors += 1
                log.exception("queryable %s failed", key)
                query.reply_err(str(e).encode())
                return
            query.reply(key, bytes(rep))

        self._declared.append(self.session.declare_queryable(key, _cb))

    def get(self, key: str, payload: bytes = b"", timeout_s: float = 2.0) -> list[bytes]:
        """Query ``key`` and return the OK replies' payloads (errors raise :class:`RpcError`)."""
        out: list[bytes] = []
        for reply in self.session.get(key, payload=payload or None, timeout=timeout_s):
            if reply.ok is not None:
                out.append(reply.ok.payload.to_bytes())
            else:
                raise RpcError(f"{key}: {reply.err.payload.to_bytes().decode(errors='replace')}")
        return out

    def ask(self, key: str, payload: bytes = b"", timeout_s: float = 15.0,
            error: type[Exception] = RpcError, who: str = "the node") -> dict[str, Any]:
        """Query ``key`` until a queryable answers or ``timeout_s`` [s] pass, and return its JSON object.

        Every failure raises ``error`` (the caller's package error) with one line: the handler failed or Zenoh
        refused the query, the reply is not a JSON object, or nobody answered in time (``who`` names the node
        the message asks about). A node that has just started may not be routed yet, hence the retries.
        """
        import zenoh

        deadline = time.monotonic() + timeout_s
        while True:
            try:
                got = self.get(key, payload, timeout_s=max(0.05, min(5.0, deadline - time.monotonic())))
            except RpcError as e:  # the handler failed: its message already names the key
                raise error(str(e)) from None
            except zenoh.ZError as e:
                raise error(f"{key}: {e}") from None
            if got:
                try:
                    reply = json.loads(got[0] or b"{}")
                except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
                    raise error(f"{key}: the reply is not JSON ({e}): {bytes(got[0][:80])!r}") from None
                if not isinstance(reply, dict):
                    raise error(f"{key}: expected a JSON object, got {reply!r:.80}")
                return reply
            if time.monotonic() >= deadline:
                raise error(f"no answer from {key} within {timeout_s:g} s (is {who} running?)")
            time.sleep(0.05)

    def alive_nodes(self, timeout_s: float = 1.0) -> list[tuple[str, str, str]]:
        """(robot_id, kind, name) of every node whose liveliness token is visible."""
        found = []
        for reply in self.session.liveliness().get(keys.ALL_NODES, timeout=timeout_s):
            if reply.ok is not None and (parsed := keys.parse_node(str(reply.ok.key_expr))):
                found.append(parsed)
        return sorted(set(found))

    def liveliness_token(self, key: str) -> None:
        """Declare a liveliness token on ``key`` (undeclared on close), besides the node's own."""
        self._declared.append(self.session.liveliness().declare_token(key))

    def watch_liveliness(self, key: str, callback: Callable[[str, bool], None]) -> None:
        """Call ``callback(token_key, alive)`` when a liveliness token matching ``key`` appears or goes."""
        import zenoh

        def _cb(sample: Any) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self.counters.callback_errors += 1
                log.exception("liveliness callback failed")

        self._declared.append(self.session.liveliness().declare_subscriber(key, _cb, history=True))

    def watch_nodes(self, key: str, callback: Callable[[tuple[str, str, str], bool], None]) -> None:
        """Call ``callback((robot_id, kind, name), alive)`` when a node matching the liveliness ``key``
        (e.g. ``keys.nodes_of(rid, "policy")``) appears (True) or disappears (False) — how the
        controller tells a dead policy from a slow one. Nodes already alive are reported at once."""
        import zenoh

        def _cb(sample: Any) -> None:
            parsed = keys.parse_node(str(sample.key_expr))
            if parsed is None:
                return
            try:
                callback(parsed, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self.counters.callback_errors += 1
                log.exception("liveliness callback failed")

        self._declared.append(self.session.liveliness().declare_subscriber(key, _cb, history=True))

    def __repr__(self) -> str:
        return f"Node({self.kind}/{self.name} @ {self.robot_id}, {self.counters.as_dict()})"
