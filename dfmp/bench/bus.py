"""Bus benchmarks: round trip between two processes (joint state, 640x480 JPEG), message
encode/decode cost, and rate-loop jitter at 30 Hz and 500 Hz."""

from __future__ import annotations

import threading
import time
import timeit

import numpy as np

from dfmp.bench._util import pct, quick, row


def _round_trips(node, pub, payload: bytes, n: int) -> list[float]:
    got = threading.Event()
    node.subscribe_raw("dfmp/bench/pong/**", lambda k, b: got.set())
    out = []
    for _ in range(20):  # warm-up (routes, SHM buffers)
        got.clear()
        pub.put(payload)
        got.wait(2.0)
    for _ in range(n):
        got.clear()
        t0 = time.perf_counter()
        pub.put(payload)
        if not got.wait(2.0):
            raise RuntimeError("echo did not answer within 2 s")
        out.append(time.perf_counter() - t0)
    return out


def bench_round_trip() -> list[dict]:
    from dfmp.bus import Node, spawn_process, stop_process
    from dfmp.bus import process as bproc
    from dfmp.bus.selftest import demo_joint_state, demo_jpeg, echo_main
    from dfmp.messages import CameraFrame, encode

    n = 300 if quick() else 2000
    ready = bproc.event()
    proc = spawn_process(echo_main, "bench", ready)
    rows = []
    try:
        if not ready.wait(30):
            raise RuntimeError("echo process did not start")
        with Node("bench-ping", kind="tool", robot_id="bench", handle_signals=False) as node:
            for label, payload, sub in (
                ("joint state", encode(demo_joint_state()), "state"),
                ("640x480 JPEG frame", encode(CameraFrame(time.time_ns(), "front", 640, 480, "jpeg", demo_jpeg())), "frame"),
            ):
                pub = node.session.declare_publisher(f"dfmp/bench/ping/{sub}", express=True)
                # wait until the echo's subscriber is matched
                rt = _round_trips(node, pub, payload, n)
                pub.undeclare()
                rows += [
                    row("bus", f"round trip {label} ({len(payload) // 1024} KiB) p50", pct(rt, 50), "ms"),
                    row("bus", f"round trip {label} p99", pct(rt, 99), "ms", "≤ 1 ms" if label == "joint state" else ""),
                ]
    finally:
        stop_process(proc)
    return rows


def bench_codec() -> list[dict]:
    from dfmp.bus.selftest import demo_joint_state, demo_jpeg
    from dfmp.messages import ActionChunk, CameraFrame, decode, encode

    msgs = {
        "joint state (6 DoF)": demo_joint_state(),
        "camera frame (JPEG)": CameraFrame(1, "front", 640, 480, "jpeg", demo_jpeg()),
        "action chunk 16x7": ActionChunk(1, 33_333_333, np.zeros((16, 7))),
    }
    rows = []
    number = 2000 if quick() else 20000
    for label, msg in msgs.items():
        payload = encode(msg)
        t_enc = min(timeit.repeat(lambda m=msg: encode(m), number=number, repeat=5)) / number
        t_dec = min(timeit.repeat(lambda p=payload: decode(p), number=number, repeat=5)) / number
        target = "≤ 20 µs" if label.startswith("joint") else ""
        rows.append(row("bus", f"encode+decode {label}", (t_enc + t_dec) * 1e6, "µs", target))
    return rows


def bench_rate_loop() -> list[dict]:
    from dfmp.rate import RateLoop

    rows = []
    for hz, seconds, target in ((30.0, 4.0 if quick() else 20.0, "≤ 0.5 ms"), (500.0, 2.0 if quick() else 10.0, "")):
        loop = RateLoop(hz)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            loop.sleep()
        s = loop.stats()
        rows += [
            row("bus", f"rate loop {hz:g} Hz jitter p50", s.jitter_p50_ms, "ms"),
            row("bus", f"rate loop {hz:g} Hz jitter p99", s.jitter_p99_ms, "ms", target),
            row("bus", f"rate loop {hz:g} Hz overruns ({s.cycles} cycles)", s.overruns, "count"),
        ]
    return rows


def run() -> list[dict]:
    return bench_codec() + bench_round_trip() + bench_rate_loop()
