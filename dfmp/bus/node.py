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
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from dfmp.bus import keys, local
from dfmp.bus.config import BusConfig
from dfmp.bus.signals import StopSignal
from dfmp.errors import DfmpError
from dfmp.messages import MessageError, decode, encode

log = logging.getLogger("dfmp.bus")
M = TypeVar("M")
CLOSE_TIMEOUT_S = 5.0
"""How long [s] :meth:`Node.close` waits for Zenoh's undeclares and session close before it logs and goes on."""


def release_zenoh(session: Any, declared: list[Any], timeout_s: float = CLOSE_TIMEOUT_S, who: str = "node") -> bool:
    """Undeclare ``declared`` (newest first) and close ``session``, waiting at most ``timeout_s`` [s] in
    all; True when everything was released cleanly.

    Zenoh's teardown can block (and then raise "close operation timed out", or never return) when
    peers leave at the same moment: a connect to a peer that is itself closing is not cancelled
    (eclipse-zenoh/zenoh#2733). A stopping process must still stop, so a teardown that does not
    finish is logged with the step it was in and left to a daemon thread (Zenoh's calls release the
    GIL, so the wait here can time out); the process then exits and the peers' leases expire.
    """
    done = threading.Event()
    step = ["undeclaring"]
    errors: list[str] = []

    def run() -> None:
        try:
            while declared:
                ent = declared.pop()
                step[0] = f"undeclaring {ent!r:.80}"
                try:
                    ent.undeclare()
                except Exception as e:  # already gone
                    log.debug("undeclare failed: %s", e)
                del ent  # dropped here, while the caller waits (see the join below)
            if session is not None:
                step[0] = "closing the session"
                try:
                    session.close()
                except Exception as e:
                    errors.append(str(e))
        finally:
            done.set()

    worker = threading.Thread(target=run, name=f"zenoh-release-{who}", daemon=True)
    worker.start()
    if done.wait(timeout_s):
        # Let the thread end before the caller goes on: a Zenoh object dropped on a daemon thread while
        # the interpreter finalizes aborts the process ("FATAL: exception not rethrown").
        worker.join()
    else:
        log.warning("%s: Zenoh's teardown did not finish within %.0f s (stuck %s); leaving it behind", who,
                    timeout_s, step[0])
        return False
    if errors:
        log.warning("%s: Zenoh's session close failed: %s", who, errors[0])
        return False
    return True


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
        self._stop = StopSignal(f"{self.kind}/{self.name}")
        self._handle_signals = handle_signals
        self._liveliness = liveliness
        self._exclusive = exclusive
        self._declared: list[Any] = []
        self._session: Any = None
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
            if self._handle_signals:
                self._stop.install()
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

    def close(self) -> None:
        """Undeclare everything (newest first) and close the session. Safe to call twice."""
        self._stop.set()
        if self._declared or self._session is not None:
            declared, self._declared = self._declared, []
            session, self._session = self._session, None
            release_zenoh(session, declared, who=f"{self.kind}/{self.name}")
        if self._local is not None:
            local.release(self._local)
            self._local = None
        self._stop.restore()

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

        Waits in slices of :data:`dfmp.bus.signals.POLL_S` (see :mod:`dfmp.bus.signals`: the signal handler
        takes no lock, and a SIGTERM the kernel hands to one of Zenoh's threads runs its Python handler only
        when the main thread next executes bytecode).
        """
        return self._stop.wait(timeout_s)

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

    def get_until(self, key: str, payload: bytes = b"", timeout_s: float = 2.0) -> list[bytes]:
        """Query ``key`` until a queryable answers (its OK replies' payloads) or ``timeout_s`` [s] pass (``[]``).

        A node that has just started, or a session that has just opened, may not be routed yet: a query with no
        known route returns at once, empty, hence the retries. Errors raise :class:`RpcError` (the handler failed)
        or Zenoh's ``ZError`` (the query was refused).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            got = self.get(key, payload, timeout_s=max(0.05, min(5.0, deadline - time.monotonic())))
            if got or time.monotonic() >= deadline:
                return got
            time.sleep(0.05)

    def ask(self, key: str, payload: bytes = b"", timeout_s: float = 15.0,
            error: type[Exception] = RpcError, who: str = "the node") -> dict[str, Any]:
        """Query ``key`` until a queryable answers or ``timeout_s`` [s] pass (:meth:`get_until`), and return its
        JSON object.

        Every failure raises ``error`` (the caller's package error) with one line: the handler failed or Zenoh
        refused the query, the reply is not a JSON object, or nobody answered in time (``who`` names the node
        the message asks about).
        """
        import zenoh

        try:
            got = self.get_until(key, payload, timeout_s)
        except RpcError as e:  # the handler failed: its message already names the key
            raise error(str(e)) from None
        except zenoh.ZError as e:
            raise error(f"{key}: {e}") from None
        if not got:
            raise error(f"no answer from {key} within {timeout_s:g} s (is {who} running?)")
        try:
            reply = json.loads(got[0] or b"{}")
        except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
            raise error(f"{key}: the reply is not JSON ({e}): {bytes(got[0][:80])!r}") from None
        if not isinstance(reply, dict):
            raise error(f"{key}: expected a JSON object, got {reply!r:.80}")
        return reply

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
