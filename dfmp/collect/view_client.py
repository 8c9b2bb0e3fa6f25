"""A minimal Foxglove WebSocket client: watches the live view (:mod:`dfmp.collect.view`) as Foxglove does.

The tests and ``python -m dfmp.bench view`` use it. Protocol (``foxglove.sdk.v1``): the server sends
``advertise`` (JSON, its channels: id, topic, schema); the client sends ``subscribe`` (JSON, its own
subscription ids per channel id); the server then sends binary message data: opcode ``0x01``,
subscription id (u32 LE), log time (u64 LE) [ns], payload. A subscription the server did not take yet
(it can answer "unknown channel" right after advertising one) is sent again each second until a
message arrives on it.
May import: ``websockets``.
"""

from __future__ import annotations

import asyncio
import json
import re
import struct
import threading
import time
from collections.abc import Callable, Iterable

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


async def watch(port: int, on_message: Callable[[str, int, bytes], bool | None], topics: set[str] | None = None,
                deadline_s: float = 60.0, stop: threading.Event | None = None, host: str = "127.0.0.1") -> None:
    """Subscribe to ``topics`` (None: every advertised one) of the server on ``host:port`` and call
    ``on_message(topic, log_time_ns, payload)`` per message, until it returns True, ``deadline_s`` [s]
    pass or ``stop`` is set."""
    import websockets

    async with websockets.connect(f"ws://{host}:{port}", subprotocols=SUBPROTOCOLS, max_size=None) as ws:
        channels: dict[int, str] = {}  # channel id -> topic
        subs: dict[int, str] = {}  # subscription id -> topic
        flowing: set[str] = set()
        end = time.monotonic() + deadline_s
        next_try = 0.0
        while time.monotonic() < end and not (stop is not None and stop.is_set()):
            if time.monotonic() >= next_try:
                new = [{"id": cid, "channelId": cid} for cid, topic in channels.items()
                       if (topics is None or topic in topics) and topic not in flowing]
                if new:
                    subs.update({s["id"]: channels[s["id"]] for s in new})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                next_try = time.monotonic() + 1.0
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "advertise":
                    channels.update({ch["id"]: ch["topic"] for ch in m["channels"]})
                    next_try = 0.0
            elif msg[0] == MESSAGE_DATA:
                sid, log_time = struct.unpack_from("<IQ", msg, 1)
                topic = subs.get(sid)
                if topic is None:
                    continue
                flowing.add(topic)
                if on_message(topic, log_time, bytes(msg[13:])):
                    return


def first_messages(port: int, want: set[str], deadline_s: float = 60.0) -> dict[str, bytes]:
    """The first payload of each topic in ``want`` that arrives within ``deadline_s`` [s] (fewer on a timeout)."""
    got: dict[str, bytes] = {}

    def keep(topic: str, _t: int, payload: bytes) -> bool:
        got.setdefault(topic, payload)
        return want <= set(got)

    asyncio.run(watch(port, keep, want, deadline_s))
    return got


VIEW_URL = re.compile(r"ws://127\.0\.0\.1:(\d+)")
"""How a ``dfmp view`` / ``--view`` process announces its port on its output (``live view on ws://127.0.0.1:PORT``)."""


def read_view_port(lines: Iterable[str], max_lines: int = 200) -> int:
    """The port a starting view process announces: read ``lines`` (e.g. a child's text stdout) until the
    ``ws://127.0.0.1:PORT`` line; raises ``RuntimeError`` with what it read when none comes in ``max_lines``."""
    seen: list[str] = []
    for line in lines:
        if m := VIEW_URL.search(line):
            return int(m.group(1))
        seen.append(line)
        if len(seen) >= max_lines:
            break
    raise RuntimeError(f"no view port announced in {len(seen)} lines: {''.join(seen)[-2000:]}")
