"""A live view in Foxglove: the bus of one robot, re-published on a Foxglove WebSocket server.

``dfmp view --robot ur5`` starts a foxglove-sdk WebSocket server (127.0.0.1:8765 by default; nothing
listens beyond loopback unless ``--host`` says so) and streams, as they arrive on ``dfmp/<rid>/...``:

    /state, /command, /leader, /objects   foxglove.JointStates  (the recorder's conversion, one source)
    /ee_pose                              foxglove.PosesInFrame
    /camera/<name>                        foxglove.CompressedImage (jpeg/png) or foxglove.RawImage (rgb8, ...)
    /policy/chunk                         JSON: the current action chunk as a trajectory
                                          (``t`` [s from its stamp], ``actions`` (T, D), one array per dim)
    /events                               foxglove.Log (episode start / keep / discard)
    /controller/status                    JSON, polled from the controller's status queryable (deploy)

``dfmp view --episode FILE.mcap`` plays a recorded episode into the same topics (looping, at its recorded
pace or ``--speed``). Open Foxglove, "Open connection" -> ``ws://127.0.0.1:8765``, and import the layout ``dfmp/collect/foxglove_layout.json``.

:class:`LiveView` is the component (bus payloads in, channel messages out, no I/O of its own beyond the
foxglove context it logs to); :func:`run_view` is the node that wires it to Zenoh and a server.
May import: ``dfmp`` (bus, messages), ``dfmp.collect.mcap_schemas``, ``foxglove``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from dfmp.bus import keys
from dfmp.collect.errors import CollectError
from dfmp.collect.mcap_schemas import SCHEMA_OF, Stream, encode_record, schema_data
from dfmp.messages import (
    ActionChunk,
    CameraFrame,
    EndEffectorPose,
    EpisodeEvent,
    JointCommand,
    JointState,
    MessageError,
    decode,
)

log = logging.getLogger("dfmp.collect.view")

DEFAULT_PORT = 8765


class ViewError(CollectError):
    """The live view could not start (a port in use, ...)."""
RAW_IMAGE_ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1}
_STREAMS = {"state": Stream.STATE, "command": Stream.COMMAND, "leader": Stream.LEADER, "objects": Stream.OBJECTS,
            "ee_pose": Stream.EE_POSE, "episode/events": Stream.EVENTS}


def controller_status_key(robot_id: str) -> str:
    """The controller's status queryable (served by ``dfmp deploy``; the view only asks it)."""
    return f"{keys.ns(robot_id)}/controller/status"


@dataclass(frozen=True)
class ViewConfig:
    """Attributes: robot_id; host/port of the WebSocket server (loopback by default); status_hz: how often
    the controller's status is asked for [Hz] (0 = never); max_hz: per-key forwarding cap (see LiveView)."""

    robot_id: str = "ur5"
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    status_hz: float = 2.0
    max_hz: float = 60.0


class LiveView:
    """Bus payloads -> Foxglove channels of ``context`` (one channel per topic, made on first use).

    ``max_hz``: the most messages per second forwarded per key (the robot state comes at the driver's
    500 Hz; a screen needs far fewer): a sample that arrives sooner after the last one forwarded on its key
    is skipped before it is decoded. 0 forwards everything.
    ``counters``: messages forwarded per topic, ``malformed`` payloads dropped, ``skipped`` by max_hz.
    """

    def __init__(self, robot_id: str, context: Any, max_hz: float = 60.0, now_ns: Any = time.monotonic_ns) -> None:
        self.now_ns = now_ns  # arrival clock of the max_hz cap [ns]
        self.prefix = keys.ns(robot_id) + "/"
        self.context = context
        self.min_gap_ns = int(1e9 / max_hz) if max_hz > 0 else 0
        self._last_ns: dict[str, int] = {}
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.counters: dict[str, int] = {"malformed": 0, "skipped": 0}

    def _channel(self, topic: str, kind: str) -> Any:
        import foxglove

        with self._lock:
            ch = self._channels.get(topic)
            if ch is None:
                if kind == "json":
                    ch = foxglove.Channel(topic, schema={"type": "object"}, message_encoding="json", context=self.context)
                else:
                    name, data = self._schema(kind)
                    ch = foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding="protobuf", data=data),
                                          message_encoding="protobuf", context=self.context)
                self._channels[topic] = ch
            return ch

    @staticmethod
    def _schema(kind: str) -> tuple[str, bytes]:
        """(schema name, FileDescriptorSet) of a channel: the recorder's own schema for a stream, so the view
        and a recorded episode carry the same bytes."""
        if kind == "raw_image":
            import foxglove.messages as fm

            sch = fm.RawImage.get_schema()
            return sch.name, bytes(sch.data)
        name = SCHEMA_OF[Stream(kind)]
        return name, schema_data(name)

    def _log(self, topic: str, kind: str, data: Any, stamp_ns: int) -> None:
        self._channel(topic, kind).log(data, log_time=int(stamp_ns))
        self.counters[topic] = self.counters.get(topic, 0) + 1

    def on_payload(self, key: str, payload: bytes) -> str | None:
        """Forward one bus sample; returns the topic it went to (None: not a viewed key, or dropped)."""
        if not key.startswith(self.prefix):
            return None
        if self.min_gap_ns:
            now = self.now_ns()
            if now - self._last_ns.get(key, -self.min_gap_ns) < self.min_gap_ns:
                self.counters["skipped"] += 1
                return None
            self._last_ns[key] = now
        try:
            msg = decode(payload)
        except MessageError:
            self.counters["malformed"] += 1
            return None
        return self.on_message(key[len(self.prefix) :], msg)

    def on_message(self, sub: str, msg: Any) -> str | None:
        """Forward one decoded message from key ``dfmp/<rid>/<sub>``; returns its topic (None: not viewed)."""
        if sub in _STREAMS and isinstance(msg, JointState | JointCommand | EndEffectorPose | EpisodeEvent):
            stream = _STREAMS[sub]
            self._log(stream.value, stream.value, encode_record(msg, stream), msg.stamp_ns)
            return stream.value
        if sub.startswith("camera/") and isinstance(msg, CameraFrame):
            topic = "/camera/" + sub[len("camera/") :]
            if msg.encoding in RAW_IMAGE_ENCODINGS:
                self._log(topic, "raw_image", _raw_image(msg), msg.stamp_ns)
            else:
                self._log(topic, Stream.CAMERA.value, encode_record(msg, Stream.CAMERA), msg.stamp_ns)
            return topic
        if sub == "policy/chunk" and isinstance(msg, ActionChunk):
            self._log("/policy/chunk", "json", chunk_json(msg), msg.stamp_ns)
            return "/policy/chunk"
        return None

    def on_status(self, reply: bytes, stamp_ns: int) -> None:
        """Forward one controller status reply (JSON bytes); a reply that is not JSON is dropped and counted."""
        try:
            status = json.loads(reply)
        except ValueError:
            self.counters["malformed"] += 1
            return
        self._log("/controller/status", "json", status if isinstance(status, dict) else {"status": status}, stamp_ns)


def _raw_image(msg: CameraFrame) -> bytes:
    import foxglove.messages as fm

    ch = RAW_IMAGE_ENCODINGS[msg.encoding]
    stamp = fm.Timestamp(sec=int(msg.stamp_ns // 1_000_000_000), nsec=int(msg.stamp_ns % 1_000_000_000))
    return fm.RawImage(timestamp=stamp, frame_id=msg.camera, width=msg.width, height=msg.height,
                       encoding=msg.encoding, step=msg.width * ch, data=msg.data).encode()


def chunk_json(msg: ActionChunk) -> dict:
    """An action chunk as a plottable trajectory: ``t`` [s after the observation it answers] (T,), the
    chunk's ``start_offset`` included,
    ``actions`` (T, D), and ``dim<i>`` (T,) per action dimension."""
    a = np.asarray(msg.actions, dtype=np.float64)
    t = ((msg.start_offset + np.arange(a.shape[0])) * msg.dt_ns / 1e9).round(6).tolist()
    out: dict[str, Any] = {"stamp_ns": int(msg.stamp_ns), "t": t, "actions": a.round(6).tolist()}
    out.update({f"dim{i}": a[:, i].round(6).tolist() for i in range(a.shape[1])})
    return out


def episode_messages(path: Any) -> list[tuple[int, str, Any]]:
    """A recorded episode (MCAP) as ``(stamp_ns, sub-key, message)`` in stamp order, sub-keys as on the bus."""
    from dfmp.collect.episode import read_episode

    ep = read_episode(path)
    subs = {stream: sub for sub, stream in _STREAMS.items()}
    out = [(m.stamp_ns, subs[stream], m) for stream, msgs in ep.streams.items() if stream in subs for m in msgs]
    out += [(f.stamp_ns, f"camera/{name}", f) for name, frames in ep.cameras.items() for f in frames]
    return sorted(out, key=lambda x: x[0])


def play_episode(view: LiveView, path: Any, speed: float = 1.0, stop: threading.Event | None = None,
                 clock: Any = None) -> int:
    """Play a recorded episode (a path, or :func:`episode_messages` of one) into ``view`` at ``speed`` x its
    recorded pace; returns the messages sent.

    Messages keep their recorded stamps (Foxglove plots show the episode's own time axis).
    """
    from dfmp.clock import NS_PER_S, WallClock

    if not speed > 0:
        raise ValueError(f"playback speed must be > 0, got {speed}")
    clock = clock or WallClock()
    msgs = episode_messages(path) if not isinstance(path, list) else path
    if not msgs:
        return 0
    t0, s0 = clock.now_ns(), msgs[0][0]
    sent = 0
    for stamp, sub, msg in msgs:
        if stop is not None and stop.is_set():
            break
        clock.sleep_until_ns(t0 + int((stamp - s0) / speed))
        sent += view.on_message(sub, msg) is not None
    log.info("played %d messages (%.1f s recorded)", sent, (msgs[-1][0] - s0) / NS_PER_S)
    return sent


def run_view(config: ViewConfig, stop: threading.Event | None = None, ready: Any = None) -> dict[str, int]:
    """Serve the live view until SIGINT/SIGTERM (or ``stop``); returns the per-topic counters.

    ``ready(port)`` is called once the server listens (the port is the one bound: 0 picks a free one).
    """
    import foxglove

    from dfmp.bus.node import Node, RpcError

    ctx = foxglove.Context()
    server = foxglove.start_server(name=f"dfmp {config.robot_id}", host=config.host, port=config.port, context=ctx)
    view = LiveView(config.robot_id, ctx, max_hz=config.max_hz)
    node = Node("view", "tool", config.robot_id).open()
    try:
        node.subscribe_raw(f"{keys.ns(config.robot_id)}/**", view.on_payload)
        if ready is not None:
            ready(server.port)
        stop = stop or threading.Event()
        period = 1.0 / config.status_hz if config.status_hz > 0 else 0.5
        while not (stop.is_set() or node.stopping):
            if config.status_hz > 0:
                try:
                    for reply in node.get(controller_status_key(config.robot_id), timeout_s=period):
                        view.on_status(reply, time.time_ns())
                except RpcError as e:
                    log.debug("controller status: %s", e)
            stop.wait(period)
    finally:
        node.close()
        server.stop()
    return dict(view.counters)


def serve_episode(path: Any, host: str = "127.0.0.1", port: int = DEFAULT_PORT, speed: float = 1.0, loop: bool = True,
                  stop: threading.Event | None = None, ready: Any = None) -> int:
    """Play a recorded episode into the same view (the same topics as live) on a WebSocket server, again
    and again while ``loop`` (a client that connects late sees the next pass), until SIGINT/SIGTERM or
    ``stop``. Returns the messages sent."""
    import signal

    import foxglove

    msgs = episode_messages(path)  # read (and fail) before binding anything
    if not msgs:
        raise ValueError(f"{path} holds no viewable messages")
    stop = stop or threading.Event()
    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda *_: stop.set())
    ctx = foxglove.Context()
    server = foxglove.start_server(name=f"dfmp episode {path}", host=host, port=port, context=ctx)
    view = LiveView("episode", ctx)
    sent = 0
    try:
        if ready is not None:
            ready(server.port)
        while not stop.is_set():
            sent += play_episode(view, msgs, speed=speed, stop=stop)
            if not loop:
                break
            stop.wait(0.5)
    finally:
        server.stop()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return sent


@contextmanager
def background_view(robot_id: str | None, port: int = DEFAULT_PORT, host: str = "127.0.0.1") -> Iterator[int | None]:
    """``with background_view("ur5"):`` serves the live view on a thread for the block (what ``--view`` on a
    command does); yields the bound port (None, and nothing started, when ``robot_id`` is None)."""
    if robot_id is None:
        yield None
        return
    stop, bound, failed = threading.Event(), threading.Event(), []
    port_box: list[int] = []

    def target() -> None:
        try:
            run_view(ViewConfig(robot_id=robot_id, host=host, port=port), stop=stop, ready=lambda p: (port_box.append(p), bound.set()))
        except Exception as exc:  # reported to the caller below
            failed.append(exc)
            bound.set()

    th = threading.Thread(target=target, name="dfmp-view", daemon=True)
    th.start()
    bound.wait(30.0)
    if failed:
        raise ViewError(f"the live view could not start: {failed[0]}")
    log.warning("live view on ws://%s:%d", host, port_box[0] if port_box else port)
    try:
        yield port_box[0] if port_box else None
    finally:
        stop.set()
        th.join(10.0)
