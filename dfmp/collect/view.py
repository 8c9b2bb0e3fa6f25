"""A live view in Foxglove: the bus of one robot, re-published on a Foxglove WebSocket server.

``dfmp view --robot ur5`` starts a foxglove-sdk WebSocket server (127.0.0.1:8765 by default; nothing
listens beyond loopback unless ``--host`` says so) and streams, as they arrive on ``dfmp/<rid>/...``:

    /state                                foxglove.JointStates  (the recorder's schemas and conversion, one source)
    /command                              dfmp.JointCommand (position [rad], gripper [0, 1], source)
    /leader, /objects, /ee_pose           with ``--all-streams``: dfmp.JointCommand, foxglove.JointStates,
                                          foxglove.PosesInFrame
    /camera/<name>                        foxglove.CompressedImage (the bus's jpeg/png bytes, not re-encoded)
                                          or foxglove.RawImage (rgb8, ...)
    /policy/chunk                         JSON: the current action chunk as a trajectory
                                          (``t`` [s from its stamp], ``actions`` (T, D), one array per dim)
    /events, /safety/rejected             dfmp.EpisodeEvent (episode start / keep / discard; refused commands)
    /controller/status                    JSON, polled from the controller's status queryable (deploy)
    /safety/status                        JSON, polled from the robot node's e-stop queryable (verb ``status``)

Its cost stays small beside a 500 Hz robot: it subscribes to the display copies of the state (about 30 Hz)
and of each camera (about 10 Hz) that their publishers put beside the full streams (``dfmp/<rid>/display/...``,
best effort: a slow view never makes a camera wait), so the full-rate streams never reach its session; asked for
more than those rates (``state_hz`` > 30, ``camera_hz`` > 10) it subscribes to the full streams instead. Its own
Zenoh session downsamples on ingress (in Zenoh, before any Python runs) the display streams to ``state_hz``
(30 Hz) and each camera to ``camera_hz`` (10 Hz); what passes waits in a ring of 4 samples per key (16 for the cameras) that one Python thread
reads at the display rate, so Python wakes 30 times a second however fast the robot publishes; a
message no client subscribed to is neither decoded nor encoded. Chunks, episode events and safety
rejections come each through a callback (every one counts).

``dfmp view --episode FILE.mcap`` plays a recorded episode into the same topics (looping, at its recorded
pace or ``--speed``). Open Foxglove, "Open connection" -> ``ws://127.0.0.1:8765``, and import the layout
``dfmp/collect/foxglove_layout.json``.

:class:`LiveView` is the component (bus payloads in, channel messages out, no I/O of its own beyond the
foxglove context it logs to); :func:`run_view` is the node that wires it to Zenoh and a server.
May import: ``dfmp`` (bus, messages), ``dfmp.collect.mcap_schemas``, ``foxglove``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from dfmp.bus import keys
from dfmp.bus.node import is_concrete
from dfmp.bus.signals import StopSignal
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
STOP_TIMEOUT_S = 60.0
"""How long closing a live view may take [s] before the command goes on (with a warning)."""

DEFAULT_PORT = 8765


class ViewError(CollectError):
    """The live view could not start (a port in use, ...)."""


RAW_IMAGE_ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1}
# bus sub-key -> the recorder stream (its schema and topic) a viewed message goes out as
_STREAMS = {"state": Stream.STATE, "command": Stream.COMMAND, "leader": Stream.LEADER, "objects": Stream.OBJECTS,
            "ee_pose": Stream.EE_POSE, "episode/events": Stream.EVENTS}
_TOPIC_OF = {sub: stream.value for sub, stream in _STREAMS.items()} | {"policy/chunk": "/policy/chunk",
                                                                     "command/rejected": "/safety/rejected"}
DISPLAY = ("state", "command")  # sub-keys viewed at state_hz: only the latest sample counts
EXTRA_STREAMS = ("leader", "objects", "ee_pose")  # also, with ViewConfig.all_streams (each one more 100-500 Hz stream)
CAMERAS = "camera/*"  # each camera at camera_hz
EVERY = ("policy/chunk", "episode/events", "command/rejected")  # sub-keys of which every sample is viewed
COPIES = {"state": keys.DISPLAY_STATE_HZ, CAMERAS: keys.DISPLAY_CAMERA_HZ}  # streams whose publishers put a display copy, its rate [Hz]


@dataclass(frozen=True)
class ViewConfig:
    """Attributes: robot_id; host/port of the WebSocket server (loopback by default); status_hz: how often
    the controller's and the robot's safety status are asked for [Hz] (0 = never); state_hz: the most joint
    state / command / leader / object / pose messages per second forwarded per key [Hz]; camera_hz: the
    most frames per second forwarded per camera [Hz] (both > 0; up to :data:`keys.DISPLAY_STATE_HZ` and
    :data:`keys.DISPLAY_CAMERA_HZ` the view reads the publishers' display copies, above them the full
    streams, :func:`viewed_key`); all_streams: also
    view the leader, the task objects and the end-effector poses (:data:`EXTRA_STREAMS`; each is another
    stream of up to the driver's rate that this session receives before it downsamples)."""

    robot_id: str = "ur5"
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    status_hz: float = 2.0
    state_hz: float = 30.0
    camera_hz: float = 10.0
    all_streams: bool = False

    def __post_init__(self) -> None:
        keys.check_id(self.robot_id)
        if not 0 <= self.port <= 65535:
            raise ViewError(f"view port must be in 0..65535, got {self.port}")
        for name in ("status_hz", "state_hz", "camera_hz"):
            v = getattr(self, name)
            low = 0.0 if name == "status_hz" else 1e-3  # the display rates pace the view's poll thread
            if not low <= v <= 1000.0:
                raise ViewError(f"{name} must be in [{low:g}, 1000] Hz, got {v}")


def downsampling(robot_id: str, state_hz: float, camera_hz: float) -> list[dict]:
    """Zenoh ``downsampling`` settings of the view's own session: on ingress, each display-rate key of
    ``robot_id`` at most ``state_hz`` and each camera at most ``camera_hz`` [Hz] (0 = not limited).

    Zenoh drops a sample that comes sooner than 1/freq after the last one it let through on that key,
    before any Python runs. The rules start with ``**/`` so they also match under a Zenoh ``namespace``.
    Every rule has the display copies' slack (:data:`keys.DISPLAY_GAP`: a sample may come 0.9/freq after the last):
    a rule at exactly a source's rate drops each sample that arrives a little early (measured: 30 Hz commands
    reached the client at 23 Hz, 30 Hz frames thinned to 10 Hz at 2.3-3.7 Hz). The publishers' display copies
    (state, cameras) come at about their own rate already: they are thinned only below it.
    """
    ns = keys.ns(robot_id)
    rules = []
    for subs, hz in (((*DISPLAY, *EXTRA_STREAMS), state_hz), ((CAMERAS,), camera_hz)):
        if hz <= 0:
            continue
        rules += [{"key_expr": f"**/{ns}/{sub}", "freq": float(hz) / keys.DISPLAY_GAP} for sub in subs]
        rules += [{"key_expr": f"**/{ns}/display/{sub}", "freq": float(hz) / keys.DISPLAY_GAP}
                  for sub in subs if sub in COPIES and hz < COPIES[sub]]
    return [{"messages": ["put"], "flows": ["ingress"], "rules": rules}] if rules else []


def viewed_key(robot_id: str, sub: str, config: ViewConfig) -> str:
    """The key the view subscribes to for stream ``sub``: the publisher's display copy (:func:`keys.display`) of
    the state and the cameras when the view's rate is at most the copy's, else the full stream."""
    key = f"{keys.ns(robot_id)}/{sub}"
    hz = config.camera_hz if sub == CAMERAS else config.state_hz
    return keys.display(key) if sub in COPIES and hz <= COPIES[sub] else key


class LiveView:
    """Bus payloads -> Foxglove channels of ``context`` (one channel per topic, made on first use).

    A message for a channel no sink (client, MCAP writer) subscribes to is counted ``unwatched`` and
    neither decoded nor encoded. ``counters``: messages logged per topic, ``malformed`` payloads dropped,
    ``unwatched``.
    """

    def __init__(self, robot_id: str, context: Any) -> None:
        self.prefix = keys.ns(robot_id) + "/"
        self.context = context
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.counters: dict[str, int] = {"malformed": 0, "unwatched": 0}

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

    def _log(self, topic: str, kind: str, make: Callable[[], Any], stamp_ns: int) -> bool:
        """Log ``make()`` on ``topic`` if anyone watches it (True); else count it unwatched (False)."""
        ch = self._channel(topic, kind)
        if not ch.has_sinks():
            self.counters["unwatched"] += 1
            return False
        ch.log(make(), log_time=int(stamp_ns))
        self.counters[topic] = self.counters.get(topic, 0) + 1
        return True

    def _unwatched(self, sub: str) -> bool:
        """True when ``sub``'s channel exists and nobody subscribes to it (checked before decoding)."""
        topic = _TOPIC_OF.get(sub) or ("/" + sub if sub.startswith("camera/") else None)
        ch = self._channels.get(topic) if topic else None
        return ch is not None and not ch.has_sinks()

    def on_payload(self, key: str, payload: bytes) -> str | None:
        """Forward one bus sample; returns the topic it went to (None: not a viewed key, unwatched, or dropped)."""
        if not key.startswith(self.prefix):
            return None
        sub = key[len(self.prefix) :].removeprefix("display/")  # a display copy is viewed as its stream
        if self._unwatched(sub):
            self.counters["unwatched"] += 1
            return None
        try:
            msg = decode(payload)
        except MessageError:
            self.counters["malformed"] += 1
            return None
        return self.on_message(sub, msg)

    def on_message(self, sub: str, msg: Any) -> str | None:
        """Forward one decoded message from key ``dfmp/<rid>/<sub>``; returns its topic (None: not viewed, or
        nobody watches it)."""
        if sub in _STREAMS and isinstance(msg, JointState | JointCommand | EndEffectorPose | EpisodeEvent):
            stream = _STREAMS[sub]
            topic, kind, make = stream.value, stream.value, lambda: encode_record(msg, stream)
        elif sub == "command/rejected" and isinstance(msg, EpisodeEvent):
            topic, kind, make = "/safety/rejected", Stream.EVENTS.value, lambda: encode_record(msg, Stream.EVENTS)
        elif sub.startswith("camera/") and isinstance(msg, CameraFrame):
            topic = "/" + sub
            if msg.encoding in RAW_IMAGE_ENCODINGS:
                kind, make = "raw_image", lambda: _raw_image(msg)
            else:  # the camera's own compressed bytes, passed through
                kind, make = Stream.CAMERA.value, lambda: encode_record(msg, Stream.CAMERA)
        elif sub == "policy/chunk" and isinstance(msg, ActionChunk):
            topic, kind, make = "/policy/chunk", "json", lambda: chunk_json(msg)
        else:
            return None
        return topic if self._log(topic, kind, make, msg.stamp_ns) else None

    def on_status(self, topic: str, reply: bytes, stamp_ns: int) -> None:
        """Forward one status reply (JSON bytes) on ``topic``; a reply that is not JSON is dropped and counted."""
        try:
            status = json.loads(reply)
        except ValueError:
            self.counters["malformed"] += 1
            return
        self._log(topic, "json", lambda: status if isinstance(status, dict) else {"status": status}, stamp_ns)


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


def play_episode(view: LiveView, path: Any, speed: float = 1.0, stop: threading.Event | StopSignal | None = None,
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


def start_server(name: str, host: str, port: int, context: Any) -> Any:
    """A foxglove WebSocket server on ``host:port`` for ``context``; a port in use is a :class:`ViewError`."""
    import foxglove

    if not 0 <= port <= 65535:
        raise ViewError(f"the live view's port must be in 0..65535, got {port}")
    _quiet_sdk_logs_at_exit()
    try:
        return foxglove.start_server(name=name, host=host, port=port, context=context)
    except RuntimeError as e:
        raise ViewError(f"the live view cannot listen on {host}:{port} ({e}); choose another port (0 = a free one)") from None


_exit_hook: list[Callable[[], None]] = []


def _quiet_sdk_logs_at_exit() -> None:
    """Stop the foxglove SDK forwarding its Rust log records to Python ``logging`` when the interpreter exits.

    The SDK logs from its own runtime's threads, each record taking the GIL; one that comes while the
    interpreter finalizes (a client's disconnect, the server's shutdown) makes CPython end that thread
    with ``pthread_exit``, whose unwinding the runtime's task guard catches, and the process aborts
    ("FATAL: exception not rethrown", exit -6) after its work is done (2 of 15 ``dfmp replay --real --view``
    runs on a loaded 2-core host). ``atexit`` runs before finalization, while a thread may still take the GIL."""
    if _exit_hook:
        return
    import atexit

    from foxglove import _foxglove_py

    stop = getattr(_foxglove_py, "disable_logging", None)  # the SDK's own switch ("Stop forwarding SDK logs")
    if stop is not None:
        _exit_hook.append(stop)
        atexit.register(stop)


def run_view(config: ViewConfig, stop: threading.Event | None = None, ready: Any = None) -> dict[str, int]:
    """Serve the live view until SIGINT/SIGTERM (or ``stop``); returns the per-topic counters.

    ``ready(port)`` is called once the server listens (the port is the one bound: 0 picks a free one).
    """
    import foxglove

    from dfmp.bus import BusConfig
    from dfmp.bus.node import Node, RpcError

    rid = config.robot_id
    bus = BusConfig.from_env(settings=(("downsampling", json.dumps(downsampling(rid, config.state_hz, config.camera_hz))),))
    ctx = foxglove.Context()
    server = start_server(f"dfmp {rid}", config.host, config.port, ctx)
    view = LiveView(rid, ctx)
    try:
        node = Node("view", "tool", rid, config=bus).open()
    except BaseException:
        server.stop()
        raise
    stop = stop or threading.Event()
    rings: list[Any] = []
    poller = threading.Thread(target=_poll_rings, args=(rings, view, stop, node, max(config.state_hz, config.camera_hz)),
                              name="dfmp-view-poll", daemon=True)
    try:
        import zenoh

        for sub in (*DISPLAY, CAMERAS, *(EXTRA_STREAMS if config.all_streams else ())):  # only these keys travel here
            # what came since the last poll (ingress already thinned it): Rust keeps it, no Python runs; with one
            # slot a 30 Hz stream polled at 30 Hz lost a sample whenever two arrived between polls
            capacity = 16 if sub == CAMERAS else 4
            rings.append(node.session.declare_subscriber(viewed_key(rid, sub, config), zenoh.handlers.RingChannel(capacity)))
        for sub in EVERY:  # each of these matters: a callback per sample
            node.subscribe_raw(f"{keys.ns(rid)}/{sub}", view.on_payload)
        poller.start()
        if ready is not None:
            ready(server.port)
        period = 1.0 / config.status_hz if config.status_hz > 0 else 0.5
        polled = (("/controller/status", keys.controller_status(rid), b""), ("/safety/status", keys.estop(rid), b"status"))
        while not (stop.is_set() or node.stopping):
            if config.status_hz > 0:
                for topic, key, payload in polled:  # "status" asks the e-stop queryable, never latches it
                    try:
                        for reply in node.get(key, payload=payload, timeout_s=period / 2):
                            view.on_status(topic, reply, time.time_ns())
                    except RpcError as e:
                        log.debug("%s: %s", key, e)
            stop.wait(period)
    finally:
        stop.set()
        if poller.is_alive():
            poller.join(STOP_TIMEOUT_S)  # it calls into the bus: gone before the bus closes
        for ring in rings:
            ring.undeclare()
        node.close()
        server.stop()
    return dict(view.counters)


def _poll_rings(rings: list[Any], view: LiveView, stop: threading.Event, node: Any, hz: float) -> None:
    """Forward the latest sample of each ring subscriber ``hz`` times a second [Hz] until ``stop``: one
    Python wake-up per tick, however fast the robot publishes."""
    gap_s = 1.0 / hz
    while not (stop.wait(gap_s) or node.stopping):
        for ring in rings:
            while (sample := ring.try_recv()) is not None:
                key = str(sample.key_expr)
                if not is_concrete(key):  # a put on a wildcard key names no one stream: dropped, as Node does
                    view.counters["malformed"] += 1
                    continue
                try:
                    view.on_payload(key, sample.payload.to_bytes())
                except Exception:
                    view.counters["errors"] = view.counters.get("errors", 0) + 1
                    log.exception("live view: forwarding %s failed", sample.key_expr)


@contextmanager
def served_view(name: str, host: str = "127.0.0.1", port: int = DEFAULT_PORT) -> Iterator[tuple[LiveView, int]]:
    """``with served_view("dfmp replay") as (view, port):`` a :class:`LiveView` on its own WebSocket server for
    the block, fed by the caller (no bus); ``port`` is the one bound (0 picks a free one)."""
    import foxglove

    ctx = foxglove.Context()
    server = start_server(name, host, port, ctx)
    try:
        yield LiveView("episode", ctx), server.port
    finally:
        server.stop()


def serve_episode(path: Any, host: str = "127.0.0.1", port: int = DEFAULT_PORT, speed: float = 1.0, loop: bool = True,
                  stop: threading.Event | None = None, ready: Any = None) -> int:
    """Play a recorded episode into the same view (the same topics as live) on a WebSocket server, again
    and again while ``loop`` (a client that connects late sees the next pass), until SIGINT/SIGTERM or
    ``stop``. Returns the messages sent."""
    msgs = episode_messages(path)  # read (and fail) before binding anything
    if not msgs:
        raise ValueError(f"{path} holds no viewable messages")
    halt = StopSignal("view", stop)
    halt.install()
    sent = 0
    try:
        with served_view(f"dfmp episode {path}", host, port) as (view, bound):
            if ready is not None:
                ready(bound)
            while not halt.is_set():
                sent += play_episode(view, msgs, speed=speed, stop=halt)
                if not loop:
                    break
                halt.wait(0.5)
    finally:
        halt.restore()
    return sent


class PacedFeed:
    """A lock-step replay shown live: the ``observer`` of :func:`dfmp.collect.lockstep.replay_episode` that
    holds each step until its recorded time (``speed`` x the recorded pace, on ``clock``) and logs the
    sim's state and the recorded command into ``view``, and every ``1 / camera_hz`` s a frame of each of
    ``cameras`` (:class:`dfmp.robots.cameras.Camera`), all stamped with the command's recorded time."""

    def __init__(self, view: LiveView, cameras: tuple[Any, ...] = (), camera_hz: float = 10.0, speed: float = 1.0,
                 clock: Any = None) -> None:
        from dfmp.clock import WallClock

        if not speed > 0 or not camera_hz > 0:
            raise ViewError(f"speed and camera_hz must be > 0, got {speed} and {camera_hz}")
        self.view, self.cameras, self.speed = view, cameras, speed
        self.camera_gap_ns = int(1e9 / camera_hz)
        self.clock = clock or WallClock()
        self._t0: tuple[int, int] | None = None  # (clock, recorded) time of the first command [ns]
        self._last_frame_ns: int | None = None

    def __call__(self, state: JointState, command: JointCommand) -> None:
        from dataclasses import replace

        if self._t0 is None:
            self._t0 = (self.clock.now_ns(), command.stamp_ns)
        self.clock.sleep_until_ns(self._t0[0] + int((command.stamp_ns - self._t0[1]) / self.speed))
        stamp = command.stamp_ns
        self.view.on_message("state", replace(state, stamp_ns=stamp))
        self.view.on_message("command", command)
        if self.cameras and (self._last_frame_ns is None or stamp - self._last_frame_ns >= self.camera_gap_ns):
            self._last_frame_ns = stamp
            for cam in self.cameras:
                if (frame := cam.grab()) is not None:
                    self.view.on_message(f"camera/{cam.name}", replace(frame, stamp_ns=stamp))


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
    if not bound.wait(30.0):
        stop.set()
        raise ViewError("the live view did not start within 30 s")
    if failed:
        err = failed[0]
        raise err if isinstance(err, ViewError) else ViewError(f"the live view could not start: {err}")
    try:
        yield port_box[0]
    finally:
        stop.set()
        # the view must be closed before the command returns: a thread still inside the bus's or the server's Rust
        # code when the interpreter finalizes aborts the process ("FATAL: exception not rethrown", exit -6), which
        # a loaded 2-core host hit after a 10 s wait
        th.join(STOP_TIMEOUT_S)
        if th.is_alive():
            log.warning("the live view did not stop within %.0f s", STOP_TIMEOUT_S)
