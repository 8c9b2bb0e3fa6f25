"""Small real nodes used by ``dfmp doctor``, the bus tests and ``bench/bus.py``.

They run in spawned processes, so they live in an importable module (not in a test file).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from dfmp.bus.config import BusConfig
from dfmp.bus.node import Node
from dfmp.messages import CameraFrame, EpisodeEvent, EpisodeEventKind, JointState, decode, encode

JOINTS = ("j1", "j2", "j3", "j4", "j5", "j6")


def demo_joint_state(i: int = 0) -> JointState:
    q = np.linspace(-1, 1, len(JOINTS)) + 0.001 * i
    return JointState(time.time_ns(), JOINTS, q, np.zeros(len(JOINTS)), np.zeros(len(JOINTS)), np.array([0.0]))


def demo_jpeg(width: int = 640, height: int = 480, seed: int = 0) -> bytes:
    """A JPEG of a smooth synthetic scene (realistic size, unlike noise)."""
    import cv2

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width]
    img = np.stack([(xx * 255 // width), (yy * 255 // height), np.full_like(xx, 128)], -1).astype(np.uint8)
    for _ in range(8):
        c = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.circle(img, c, int(rng.integers(10, 80)), tuple(int(v) for v in rng.integers(0, 255, 3)), -1)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    return buf.tobytes()


def publisher_main(robot_id: str, hz: float, frames: bool, malformed_every: int, ready: Any = None,
                   config: BusConfig | None = None) -> None:
    """Publish joint states (and 640x480 JPEG frames) at ``hz`` until SIGTERM; every
    ``malformed_every``-th message is followed by a garbage payload (0 = never)."""
    from dfmp.bus import keys

    jpg = demo_jpeg() if frames else b""
    with Node("selftest-pub", kind="tool", robot_id=robot_id, config=config) as node:
        pub = node.publisher(keys.state(robot_id))
        cam = node.publisher(keys.camera(robot_id, "front")) if frames else None
        if ready is not None:
            ready.set()
        i = 0
        period = 1.0 / hz
        while not node.stopping:
            pub.put(demo_joint_state(i))
            if cam is not None:
                cam.put(CameraFrame(time.time_ns(), "front", 640, 480, "jpeg", jpg, seq=i))
            if malformed_every and i % malformed_every == 0:
                node.session.put(pub.key, b"\x00garbage" + bytes([i % 256]))  # raw bytes: the session's own put
            i += 1
            node.wait(period)


def burst_main(robot_id: str, n: int, width: int, height: int, block: bool, go: Any, done: Any,
               config: BusConfig | None = None) -> None:
    """Once ``go`` is set and a subscriber matches: ``n`` raw ``width`` x ``height`` camera frames (seq 0..n-1) on
    ``camera/front`` as fast as ``put`` returns, with ``Node.publisher(block=block)``; then keep the session open
    until ``done`` is set (at most 120 s), as a camera node stays up: closing it drops
    what Zenoh still queues for a slow subscriber."""
    from dfmp.bus import keys

    raw = np.zeros((height, width, 3), np.uint8).tobytes()
    with Node("selftest-burst", kind="tool", robot_id=robot_id, config=config) as node:
        pub = node.publisher(keys.camera(robot_id, "front"), block=block)
        go.wait(30)
        t0 = time.monotonic()
        while not pub.has_subscribers and time.monotonic() - t0 < 10:
            time.sleep(0.01)
        for i in range(n):
            pub.put(CameraFrame(time.time_ns(), "front", width, height, "rgb8", raw, seq=i))
        done.wait(120)


def display_main(robot_id: str, period_ns: int, go: Any, done: Any, config: BusConfig | None = None) -> None:
    """Once ``go`` is set: joint states stamped ``k * period_ns`` (k = 0, 1, ...; synthetic stamps, about one
    per ms of wall time) on ``state`` with a display copy (``display_hz`` = :data:`keys.DISPLAY_STATE_HZ`),
    until ``done`` is set (at most 120 s)."""
    from dfmp.bus import keys

    with Node("selftest-display", kind="tool", robot_id=robot_id, config=config) as node:
        pub = node.publisher(keys.state(robot_id), display_hz=keys.DISPLAY_STATE_HZ)
        go.wait(30)
        t0, k = time.monotonic(), 0
        while not done.is_set() and time.monotonic() - t0 < 120:
            st = demo_joint_state(k)
            pub.put(JointState(k * period_ns, st.names, st.position, st.velocity, st.effort, st.gripper))
            k += 1
            time.sleep(0.001)


def echo_main(robot_id: str, ready: Any = None, config: BusConfig | None = None) -> None:
    """Echo server: re-publishes every payload of ``dfmp/<rid>/ping/**`` on ``dfmp/<rid>/pong/<same>``."""
    with Node("selftest-echo", kind="tool", robot_id=robot_id, config=config) as node:
        pubs: dict[str, Any] = {}

        def on(key: str, payload: bytes) -> None:
            sub = key.split("/ping/", 1)[1]
            if sub not in pubs:
                pubs[sub] = node.session.declare_publisher(f"dfmp/{robot_id}/pong/{sub}", express=True)
            pubs[sub].put(payload)

        node.subscribe_raw(f"dfmp/{robot_id}/ping/**", on)
        if ready is not None:
            ready.set()
        node.wait()
        for p in pubs.values():
            p.undeclare()


def roundtrip_check(payload_msg: Any) -> bool:
    """Encode/decode sanity used by the doctor."""
    return type(decode(encode(payload_msg))) is type(payload_msg)


def wait_for(pred: Any, timeout_s: float = 10.0, poll_s: float = 0.01) -> bool:
    """Poll ``pred()`` every ``poll_s`` [s] until it is true (True) or ``timeout_s`` [s] passes (False)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(poll_s)
    return False



def mesh_member_main(robot_id: str, name: str, names: tuple[str, ...], out: Any, seconds: float = 20.0,
                     config: BusConfig | None = None) -> None:
    """Announce ``name`` on ``dfmp/<rid>/mesh/<name>`` every 20 ms (an EpisodeEvent whose info is the
    name) and put ``(name, sorted names heard)`` on the queue ``out`` once every one of ``names`` was
    heard (or after ``seconds`` [s]); then keep announcing 1 s for members that started later."""
    heard: set[str] = set()
    with Node(name, kind="tool", robot_id=robot_id, config=config) as node:
        node.subscribe(f"dfmp/{robot_id}/mesh/*", EpisodeEvent, lambda ev: heard.add(ev.info))
        pub = node.publisher(f"dfmp/{robot_id}/mesh/{name}")
        hello = EpisodeEvent(0, EpisodeEventKind.START, info=name)
        t_end = time.monotonic() + seconds
        while not node.stopping and time.monotonic() < t_end and not heard.issuperset(names):
            pub.put(hello)
            node.wait(0.02)
        out.put((name, tuple(sorted(heard))))
        t_end = time.monotonic() + 1.0
        while not node.stopping and time.monotonic() < t_end:
            pub.put(hello)
            node.wait(0.02)


def signal_inside_wait_main() -> None:
    """SIGTERM this process while its main thread holds the stop event's lock (where ``Event.wait``
    holds it, around the flag check): a handler that took that lock would wait for ever. Exits 0 once
    the stop was seen."""
    import os
    import signal

    from dfmp.bus.signals import StopSignal

    halt = StopSignal("selftest")
    halt.install()
    with halt.event._cond:  # CPython's Event: the Condition whose lock wait() and set() take
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(10_000):  # the handler runs between two of these bytecodes, the lock held
            pass
    if not halt.wait(10.0):
        raise SystemExit(3)


def interrupted_main() -> None:
    """Be interrupted as Ctrl-C interrupts a child outside a node: SIGINT with Python's KeyboardInterrupt handler
    (set here, since a shell's background job inherits SIGINT ignored)."""
    import signal

    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.raise_signal(signal.SIGINT)
