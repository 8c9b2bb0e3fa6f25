"""Collect benchmarks: recorder throughput (three 640x480 JPEG cameras at 30 fps + state at 500 Hz:
the writer thread's CPU share and frames dropped), export speed (episodes/s), the Gello leader
loop rate for 7 emulated servos at 1 Mbaud (wire time emulated), and leader -> command latency
through Zenoh (leader node -> teleop bridge node -> back, p50/p99), and the stream rates one live
``dfmp collect`` episode reaches (state, command, camera fps, frames lost)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from dfmp.bench._util import pct, quick, row
from dfmp.bus import BusConfig

B = "collect"


def _camera_jpeg(seed: int, h: int = 480, w: int = 640) -> bytes:
    """A 640x480 JPEG with camera-like content (gradients, shapes, sensor noise): ~50-90 KB."""
    import cv2

    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(x * 255 // w), (y * 255 // h), ((x + y) * 127 // (w + h)) + 60], -1).astype(np.uint8)
    for _ in range(25):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        cv2.rectangle(img, tuple(int(v) for v in rng.integers(0, [w, h])), tuple(int(v) for v in rng.integers(0, [w, h])), c, -1)
    img = np.clip(img.astype(np.int16) + rng.normal(0, 4, img.shape).astype(np.int16), 0, 255).astype(np.uint8)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def bench_recorder() -> list[dict]:
    from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder, QueuedRecorder
    from dfmp.messages import CameraFrame, JointCommand, JointState

    seconds = 3.0 if quick() else 10.0
    jpegs = [_camera_jpeg(s) for s in range(32)]  # distinct frames: no unrealistic compression
    names = tuple(f"j{i}" for i in range(7))
    with tempfile.TemporaryDirectory() as d:
        rec = QueuedRecorder(EpisodeRecorder(Path(d) / "e.mcap", EpisodeMetadata(robot="panda", task="bench", joint_names=names)))
        t0 = time.perf_counter_ns()
        seq = {c: 0 for c in ("front", "side", "wrist")}
        offset = {c: 11 * i for i, c in enumerate(seq)}
        k_state = 0
        n_frames = 0
        while True:
            now = time.perf_counter_ns() - t0
            if now >= seconds * 1e9:
                break
            due_state = int(now / 2e6)
            while k_state <= due_state:  # 500 Hz state + command
                t = time.time_ns()
                q = np.full(7, k_state * 1e-3)
                rec.submit(JointState(t, names, q, q, q, np.array([0.5])))
                rec.submit(JointCommand(t, q, np.array([0.5]), "teleop"))
                k_state += 1
            due_frame = int(now / 33_333_333)
            for c in seq:
                while seq[c] <= due_frame:
                    rec.submit(CameraFrame(time.time_ns(), c, 640, 480, "jpeg", jpegs[(seq[c] * 3 + offset[c]) % 32], seq[c]))
                    seq[c] += 1
                    n_frames += 1
            time.sleep(0.0005)
        wall = (time.perf_counter_ns() - t0) / 1e9
        summary = rec.close()
        size = (Path(d) / "e.mcap").stat().st_size
    dropped = sum(v for k, v in rec.dropped.items() if k.startswith("/camera/"))
    return [
        row(B, "recorder CPU, 3x640x480 JPEG @30 fps + state/command @500 Hz", 100 * rec.cpu_s / wall, "% of one core", "<= 50"),
        row(B, "recorder frames dropped", dropped, "frames", "0"),
        row(B, "recorder frames written", summary.messages.get("/camera/front", 0) * 3, "frames", f"{n_frames}"),
        row(B, "recorder state messages dropped", rec.dropped.get("/state", 0), "msgs", "0"),
        row(B, "recorder file rate", size / wall / 1e6, "MB/s"),
    ]


def bench_recorder_streams() -> list[dict]:
    """The joint streams alone (no cameras, whose JPEG bytes dominate a file): 10 s of state + command
    at 500 Hz through the synchronous recorder: its CPU and the file size they make."""
    from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder
    from dfmp.messages import JointCommand, JointState

    names = tuple(f"j{i}" for i in range(7))
    with tempfile.TemporaryDirectory() as d:
        rec = EpisodeRecorder(Path(d) / "e.mcap", EpisodeMetadata(robot="panda", task="bench", joint_names=names))
        c0 = time.thread_time()
        for k in range(5000):
            t = 1_000_000_000 + k * 2_000_000
            q = np.full(7, k * 1e-3)
            rec.write(JointState(t, names, q, q, q, np.array([0.5])))
            rec.write(JointCommand(t, q, np.array([0.5]), "teleop"))
        rec.close()
        cpu = time.thread_time() - c0
        size = (Path(d) / "e.mcap").stat().st_size
    return [
        row(B, "recorder CPU, 10 s of state + command @500 Hz (no cameras)", cpu * 1e3, "ms"),
        row(B, "recorder file size, 10 s of state + command @500 Hz (no cameras)", size / 1e3, "kB"),
    ]


def _stream_main(rid: str, seconds: float, ready, go, published) -> None:
    """Spawned publisher: three 640x480 JPEG cameras at 30 fps + state and command at 500 Hz; puts the
    number of camera frames it published on the ``published`` queue at the end."""
    from dfmp.bus import BusConfig, Node, keys
    from dfmp.messages import CameraFrame, JointCommand, JointState

    jpegs = [_camera_jpeg(s) for s in range(32)]
    names = tuple(f"j{i}" for i in range(7))
    cams = ("front", "side", "wrist")
    with Node("streamer", kind="tool", robot_id=rid, config=BusConfig.from_env()) as node:
        sp, cp = node.publisher(keys.state(rid)), node.publisher(keys.command(rid))
        fp = {c: node.publisher(keys.camera(rid, c)) for c in cams}
        ready.set()
        go.wait(60)
        t0 = time.perf_counter_ns()
        k = f = 0
        while (now := time.perf_counter_ns() - t0) < seconds * 1e9:
            while k <= now // 2_000_000:
                q = np.full(7, k * 1e-3)
                sp.put(JointState(time.time_ns(), names, q, q, q, np.array([0.5])))
                cp.put(JointCommand(time.time_ns(), q, np.array([0.5]), "teleop"))
                k += 1
            while f <= now // 33_333_333:
                for i, c in enumerate(cams):
                    fp[c].put(CameraFrame(time.time_ns(), c, 640, 480, "jpeg", jpegs[(3 * f + 11 * i) % 32], f))
                f += 1
            time.sleep(0.0005)
        published.put(len(cams) * f)
        time.sleep(0.5)  # let the last frames leave before the session closes (teardown is not the recorder's loss)


def bench_recorder_node() -> list[dict]:
    """The live recorder as a process: Zenoh subscriptions (decode) + queue + MCAP writer, fed by
    another process; CPU = this process's CPU time over the window."""
    from dfmp.bus import BusConfig, Node, keys, spawn_process, stop_process
    from dfmp.bus import process as bproc
    from dfmp.collect.mcap_schemas import Stream
    from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder, QueuedRecorder
    from dfmp.messages import CameraFrame, JointCommand, JointState
    from dfmp.robots.cameras import FrameGapCounter

    rid = "benchrec"
    seconds = 3.0 if quick() else 10.0
    ready, go, published = bproc.event(), bproc.event(), bproc.queue()
    p = spawn_process(_stream_main, rid, seconds, ready, go, published)
    try:
        if not ready.wait(120):
            raise RuntimeError("stream publisher did not start")
        with tempfile.TemporaryDirectory() as d, Node("rec", kind="recorder", robot_id=rid, config=BusConfig.from_env()) as node:
            rec = QueuedRecorder(EpisodeRecorder(Path(d) / "e.mcap", EpisodeMetadata(robot="panda", task="bench")))
            gaps = FrameGapCounter()

            def on_frame(m: CameraFrame) -> None:
                gaps.update(m)
                rec.submit(m, Stream.CAMERA, time.time_ns())

            node.subscribe(keys.state(rid), JointState, lambda m: rec.submit(m, Stream.STATE, time.time_ns()))
            node.subscribe(keys.command(rid), JointCommand, lambda m: rec.submit(m, Stream.COMMAND, time.time_ns()))
            node.subscribe(keys.cameras(rid), CameraFrame, on_frame)
            time.sleep(1.0)  # discovery
            c0, t0 = time.process_time(), time.perf_counter()
            go.set()
            sent = int(published.get(timeout=seconds + 30))
            p.join(10)
            time.sleep(0.2)
            cpu, wall = time.process_time() - c0, time.perf_counter() - t0
            s = rec.close()
    finally:
        stop_process(p)
    frames = sum(v for k, v in s.messages.items() if k.startswith("/camera/"))
    return [
        row(B, "recorder process CPU over Zenoh (3 cams @30 fps + 2x500 Hz)", 100 * cpu / wall, "% of one core", "<= 50"),
        row(B, "recorder process frames dropped (queue + seq gaps)", sum(v for k, v in rec.dropped.items() if k.startswith("/camera/")) + sum(gaps.dropped.values()), "frames", "0"),
        row(B, "recorder process frames written (target: the frames the publisher sent)", frames, "frames", f"{sent}"),
    ]


def bench_export() -> list[dict]:
    from dfmp.collect.export import ExportConfig, export_episodes
    from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder
    from dfmp.messages import CameraFrame, JointCommand, JointState

    n_ep, seconds = (3, 5.0) if quick() else (5, 10.0)
    names = tuple(f"j{i}" for i in range(6))
    jpeg = _camera_jpeg(0)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        paths = []
        for e in range(n_ep):
            p = Path(d) / f"episode_{e:04d}.mcap"
            rec = EpisodeRecorder(p, EpisodeMetadata(robot="ur5", task="bench", joint_names=names))
            for k in range(int(seconds * 500)):
                t = k * 2_000_000
                q = np.full(6, k * 1e-3 + e)  # distinct episodes (identical files would be skipped as duplicates)
                rec.write(JointState(t, names, q, q, q, np.array([0.0])))
                if k % 5 == 0:
                    rec.write(JointCommand(t, q, np.array([0.0]), "teleop"))
                if k % 17 == 0:
                    rec.write(CameraFrame(t, "front", 640, 480, "jpeg", jpeg, k // 17))
            rec.close()
            paths.append(p)
        for label, cfg in (("with 1 camera -> 96x96", ExportConfig()), ("state only", ExportConfig(image_hw=None))):
            rep = export_episodes(paths, Path(d) / f"{label[:4]}.zarr", cfg)
            rows.append(row(B, f"export {seconds:.0f} s episodes ({label})", rep.episodes / rep.seconds, "episodes/s"))
    return rows


def bench_gello() -> list[dict]:
    from dfmp.collect.leaders.dxl_emulator import EmulatorProcess
    from dfmp.collect.leaders.gello import GelloLeader
    from dfmp.collect.leaders.gello_config import GelloConfig, GripperConfig

    cfg = GelloConfig("panda", tuple(range(1, 7)), (1,) * 6, (0,) * 6, (0,) * 6, GripperConfig(7, 0, 100), baud=1_000_000)
    seconds = 1.0 if quick() else 3.0
    rows = []
    for timing in (True, False):
        with EmulatorProcess({i: 2048 for i in range(1, 8)}, baud=1_000_000, emulate_timing=timing) as emu, GelloLeader(cfg, emu.port) as leader:
            from dfmp.collect.errors import LeaderError

            dts, failed = [], 0
            t_end = time.perf_counter() + seconds + 0.1
            k = 0
            while time.perf_counter() < t_end:
                t = time.perf_counter()
                try:
                    leader.read()
                except LeaderError:  # a timed-out sync read (the SDK waits ~34 ms): counted, loop goes on
                    failed += 1
                k += 1
                if k > 20:  # after warm-up
                    dts.append(time.perf_counter() - t)
        what = "wire time emulated" if timing else "pty, no wire time"
        rows.append(row(B, f"gello loop, 7 servos @1 Mbaud ({what})", 1.0 / float(np.mean(dts)), "Hz", ">= 200" if timing else ""))
        rows.append(row(B, f"gello read p99 ({what})", pct(dts, 99), "ms"))
        rows.append(row(B, f"gello failed reads ({what})", failed, "reads"))
    return rows


def measure_teleop_latency(n: int = 1000, rate_hz: float = 200.0, bus: BusConfig | None = None) -> np.ndarray:
    """Leader -> command latency through a teleop node in another process [s], (n,).

    This process publishes leader readings (stamped at send) and a follower state; the spawned
    teleop node turns each into a command; latency = command arrival − leader stamp.
    """
    import threading

    from dfmp.bus import Node, keys, spawn_process, stop_process
    from dfmp.bus import process as bproc
    from dfmp.clock import NS_PER_S
    from dfmp.collect.errors import CollectError
    from dfmp.collect.nodes import TeleopNodeConfig, run_teleop_node
    from dfmp.messages import JointCommand, JointState
    from dfmp.robots.lease import LeaseTable, serve_lease

    rid = "benchteleop"
    bus = bus or BusConfig.from_env()
    ready = bproc.event()
    p = spawn_process(run_teleop_node, TeleopNodeConfig(rid, start_active=True), bus=bus, ready=ready, name="dfmp-teleop-bench")
    lat: list[float] = []
    got = threading.Event()
    try:
        if not ready.wait(120.0):
            raise CollectError("teleop node did not start")
        with Node("bench", kind="tool", robot_id=rid, config=bus) as node:
            def on_cmd(msg: JointCommand) -> None:
                lat.append((time.time_ns() - msg.stamp_ns) / NS_PER_S)
                got.set()

            node.subscribe(keys.command(rid), JointCommand, on_cmd)
            serve_lease(node, rid, LeaseTable())  # this process stands for the robot: it grants the lease
            state_pub = node.publisher(keys.state(rid))
            lead_pub = node.publisher(keys.leader(rid))
            names = tuple(f"j{i}" for i in range(7))
            q = np.zeros(7)
            for _ in range(20):
                state_pub.put(JointState(time.time_ns(), names, q, q, q, np.zeros(1)))
                time.sleep(0.05)
            period = 1.0 / rate_hz
            warm = 50
            for k in range(n + warm):
                got.clear()
                lead_pub.put(JointCommand(time.time_ns(), q, np.zeros(1), "leader:bench"))
                got.wait(0.5)
                if k == warm:
                    lat.clear()
                time.sleep(period)
    finally:
        stop_process(p)
    return np.asarray(lat)


def bench_teleop_latency() -> list[dict]:
    lat = measure_teleop_latency(n=300 if quick() else 2000)
    return [
        row(B, "leader -> command latency via Zenoh p50", pct(lat, 50), "ms"),
        row(B, "leader -> command latency via Zenoh p99", pct(lat, 99), "ms", "<= 2"),
    ]


def bench_live_collect() -> list[dict]:
    """One live ``dfmp collect`` episode (sim node, scripted leader, teleop node, recorder; 96x96
    camera at 30 fps): the rates each stream reached, from the recorded episode's stamps."""
    import json

    from dfmp.collect.episode import read_episode
    from dfmp.collect.mcap_schemas import Stream
    from dfmp.collect.session import CollectConfig, run_collect

    seconds = 3.0 if quick() else 8.0
    with tempfile.TemporaryDirectory() as d:
        cfg = CollectConfig(robot="ur5", task="pick_place", episodes=1, out=Path(d), fast=False, cameras=("front",),
                            max_seconds=seconds, keep_failures=True)
        run_collect(cfg)
        ep = read_episode(Path(d) / "episodes" / "episode_0000.mcap")

    def hz(msgs: list) -> float:
        t = sorted(m.stamp_ns for m in msgs)
        return (len(t) - 1) * 1e9 / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0

    lost = json.loads(ep.end.get("frames_lost", "{}")).get("front", 0)
    return [
        row(B, f"live collect {seconds:.0f} s: state rate (sim node)", hz(ep.streams.get(Stream.STATE, [])), "Hz", "500"),
        row(B, f"live collect {seconds:.0f} s: command rate (teleop node)", hz(ep.streams.get(Stream.COMMAND, [])), "Hz", "100"),
        row(B, f"live collect {seconds:.0f} s: camera rate", hz(ep.cameras.get("front", [])), "fps", "30"),
        row(B, f"live collect {seconds:.0f} s: camera frames lost", lost, "frames", "<= 2"),
    ]


def bench_sim_node_cameras() -> list[dict]:
    """The sim node (``dfmp.sim.node``, what live collect and deploy run) in this process for a few seconds
    with 0, 1 and 2 cameras at 96x96 / 30 fps: the physics rate it held on the wall clock, and the share
    of 500 Hz ticks it skipped (the rate loop never bursts, so a skipped tick is sim time lost)."""
    from dfmp.bus import Node
    from dfmp.clock import WallClock
    from dfmp.rate import RateLoop
    from dfmp.sim.node import SimNode, SimNodeConfig

    seconds = 2.0 if quick() else 6.0
    rows = []
    for cams in ((), ("front",), ("front", "wrist")):
        with Node("bench-sim", kind="robot", robot_id="benchsim", handle_signals=False) as node:
            sim = SimNode(SimNodeConfig("benchsim", "ur5", "pick_place", cameras=cams, image_hw=(96, 96)), node)
            try:
                with sim.driver:
                    loop = RateLoop(sim.driver.rate_hz, WallClock())
                    t0 = time.perf_counter()
                    while time.perf_counter() - t0 < seconds:
                        loop.sleep()
                        sim.cycle()
                    wall = time.perf_counter() - t0
                    st = loop.stats()
            finally:
                sim.close()
        what = "+".join(cams) or "no cameras"
        rows.append(row(B, f"sim node physics rate ({what}, 96x96 @ 30 fps)", sim.adapter.cycles / wall, "Hz", "500"))
        rows.append(row(B, f"sim node ticks skipped ({what})", 100.0 * st.skipped / max(1, st.cycles), "%", "<= 1"))
    return rows


def run() -> list[dict]:
    out = bench_gello() + bench_export() + bench_recorder() + bench_recorder_streams() + bench_recorder_node()
    try:
        out += bench_sim_node_cameras() + bench_teleop_latency() + bench_live_collect()
    except ImportError:
        pass
    return out


if __name__ == "__main__":
    for r in run():
        print(r)
