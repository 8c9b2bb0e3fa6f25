"""Bimanual benchmarks (``python -m dfmp.bench bimanual``).

- **clearance per target**: what the safety layer's arm–arm / arm–table check costs on ``panda_bimanual``,
  coal on the fitted capsules (the default) beside coal on the URDF meshes, and how conservative the
  capsules are (capsule distance minus mesh distance over random configurations);
- **safety filter per fresh command** with and without the check (a 30 Hz teleop stream, rate-limited:
  each target is swept in one or two steps);
- **live bimanual leader**: two emulated Gello buses (Dynamixel protocol 2.0 emulators in their own
  processes, wire time at 1 Mbaud emulated) read by one Gello leader node at 250 Hz and this process
  standing for the robot (state + lease): each bus's read rate and leader → command latency (the
  leader's read stamp to the command's arrival here), p50 / p99, with the teleop bridge in the leader's
  process (``dfmp collect``: one bus hop) and in a teleop node of its own (two hops), in the same run.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from dfmp.bench._util import pct, quick, row

B = "bimanual"
ROBOT = "panda_bimanual"


def _timed(fn, n: int) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        fn(i)
        out[i] = time.perf_counter() - t
    return out


def _free_run(leader, seconds: float, error: type[Exception]) -> tuple[float, float, int]:
    """Read ``leader`` back to back for ``seconds``: (readings/s, p99 of one reading [ms], failed readings).
    A timed-out sync read is counted and the loop goes on, as in the leader node."""
    failed, dts, k = 0, [], 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds + 0.1:
        t = time.perf_counter()
        try:
            leader.read()
        except error:
            failed += 1
        k += 1
        if k > 20:  # after warm-up
            dts.append(time.perf_counter() - t)
    return 1.0 / float(np.mean(dts)), pct(dts, 99), failed


def bench_clearance() -> list[dict]:
    from dfmp.robots.collision import CollisionChecker
    from dfmp.robots.spec import get_robot_spec

    spec = get_robot_spec(ROBOT)
    rng = np.random.default_rng(0)
    qs = np.clip(spec.q_home + rng.normal(0, 0.6, (400, spec.n_joints)), spec.q_min, spec.q_max)
    caps = CollisionChecker(spec)
    mesh = CollisionChecker(spec, geometry="mesh")
    n = 200 if quick() else 2000
    t_caps = _timed(lambda i: caps.clearance(qs[i % len(qs)]), n)
    t_mesh = _timed(lambda i: mesh.clearance(qs[i % len(qs)]), 20 if quick() else 100)
    arm_caps, arm_mesh = CollisionChecker(spec, table_z_m=None), CollisionChecker(spec, geometry="mesh", table_z_m=None)
    gap = np.array([arm_mesh.clearance(q).distance_m - arm_caps.clearance(q).distance_m for q in qs[:50 if quick() else 200]])
    return [
        row(B, f"clearance per target, capsules ({caps.n_pairs} pairs) p50", pct(t_caps, 50, 1e6), "us"),
        row(B, "clearance per target, capsules p99", pct(t_caps, 99, 1e6), "us", "<< 1000 (a 1 kHz cycle)"),
        row(B, f"clearance per target, URDF meshes ({mesh.n_pairs} pairs) p50", pct(t_mesh, 50, 1e6), "us"),
        row(B, "capsules are never farther than the meshes (violations)", float(np.sum(gap < -1e-9)), "configs", "0"),
        row(B, "capsule conservatism (mesh - capsule distance) median", float(np.median(gap)) * 1e3, "mm"),
    ]


def bench_safety_filter() -> list[dict]:
    from dfmp.robots.safety import Command, SafetyConfig, SafetyLayer
    from dfmp.robots.spec import get_robot_spec

    spec = get_robot_spec(ROBOT)
    n = 200 if quick() else 1500
    rows = []
    for on in (False, True):
        layer = SafetyLayer(spec, SafetyConfig(watchdog_timeout_s=1.0, collision=on))
        layer.reset(spec.q_home, np.zeros(2))

        def one(i: int, layer: SafetyLayer = layer) -> None:
            t_ns = (i + 1) * 33_333_333
            q = spec.q_home + 0.3 * np.sin(0.05 * i + np.arange(spec.n_joints))  # a smooth 30 Hz teleop stream
            layer.filter(t_ns, Command(q, np.zeros(2), t_ns))

        dts = _timed(one, n)
        what = "with" if on else "without"
        rows.append(row(B, f"safety filter per fresh 30 Hz command, {what} the clearance sweep, p50", pct(dts, 50, 1e6), "us"))
        rows.append(row(B, f"safety filter per fresh 30 Hz command, {what} the clearance sweep, p99", pct(dts, 99, 1e6), "us"))
        if layer.collision is not None:
            rows.append(row(B, "clearance checks per fresh 30 Hz command", layer.collision.checks / n, "checks"))
    return rows


def bench_live_leader() -> list[dict]:
    """Two emulated Gello buses -> one leader node (250 Hz) -> here, the teleop bridge in the leader's process
    (as ``dfmp collect`` runs it) and, in the same run, in a teleop node of its own."""
    from dataclasses import replace

    from dfmp.bus import BusConfig
    from dfmp.collect.errors import LeaderError
    from dfmp.collect.leaders.dxl_emulator import EmulatedGellos, gello_pose_ticks
    from dfmp.collect.leaders.gello import GelloLeader, arm_configs
    from dfmp.robots.spec import get_robot_spec

    rid, rate_hz = "benchbi", 250.0
    seconds = 3.0 if quick() else 10.0
    spec = get_robot_spec(ROBOT)
    bus = BusConfig.from_env()
    rows = []
    configs = tuple(replace(c, baud=1_000_000) for c in arm_configs(ROBOT))  # each U2D2 bus at 1 Mbaud
    buses = {c.arm: gello_pose_ticks(c, spec.q_home[sl]) for c, sl in zip(configs, spec.joint_slices(), strict=True)}
    with EmulatedGellos(buses, baud=1_000_000, emulate_timing=True) as emu:
        # the leader alone, as fast as the buses answer: one arm's bus, then both (read at once per reading)
        for what, cfg, port in (("one Gello bus (the left arm's)", configs[0], emu.emulators["left"].port),
                                ("two Gello buses read together", configs, emu.port)):
            with GelloLeader(cfg, port) as leader:
                hz, p99, failed = _free_run(leader, min(seconds, 3.0), LeaderError)
            rows.append(row(B, f"{what}, 8 servos each @1 Mbaud (wire time emulated), free-running", hz, "Hz per bus", ">= 200"))
            rows.append(row(B, f"{what}: one reading p99", p99, "ms"))
            rows.append(row(B, f"{what}: failed readings", failed, "reads", "0"))
        for in_process in (True, False):
            rows += _live_path(emu, configs, spec, rid, rate_hz, seconds, bus, in_process)
    return rows


def _live_path(emu, configs, spec, rid: str, rate_hz: float, seconds: float, bus, in_process: bool) -> list[dict]:
    """The live leader -> command path over Zenoh: the leader node with the teleop bridge in its process (what
    ``dfmp collect`` runs) or beside it in a teleop node (two bus hops)."""
    from dfmp.bus import Node, keys, spawn_process, stop_processes
    from dfmp.bus import process as bproc
    from dfmp.clock import NS_PER_S
    from dfmp.collect.errors import CollectError
    from dfmp.collect.nodes import LeaderNodeConfig, TeleopNodeConfig, run_leader_node, run_teleop_node
    from dfmp.messages import JointCommand, JointState
    from dfmp.robots.lease import LeaseTable, serve_lease

    names = ("leader",) if in_process else ("leader", "teleop")
    ready = {n: bproc.event() for n in names}
    procs = {}
    lat: list[float] = []
    leader_lat: list[float] = []  # the leader's own message, here: the leader's hop alone
    leader_stamps: list[int] = []
    teleop = TeleopNodeConfig(rid, start_active=True)
    try:
        if not in_process:
            procs["teleop"] = spawn_process(run_teleop_node, teleop, bus=bus, ready=ready["teleop"], name="dfmp-teleop-bench")
        with Node("bench", kind="tool", robot_id=rid, config=bus) as node:
            lock = threading.Lock()
            window = [False]

            def on_cmd(msg: JointCommand) -> None:
                if window[0]:
                    with lock:
                        lat.append((time.time_ns() - msg.stamp_ns) / NS_PER_S)

            def on_leader(msg: JointCommand) -> None:
                if window[0]:
                    with lock:
                        leader_stamps.append(msg.stamp_ns)
                        leader_lat.append((time.time_ns() - msg.stamp_ns) / NS_PER_S)

            node.subscribe(keys.command(rid), JointCommand, on_cmd)
            node.subscribe(keys.leader(rid), JointCommand, on_leader)
            serve_lease(node, rid, LeaseTable())  # this process stands for the robot: it grants the lease
            state_pub = node.publisher(keys.state(rid))
            q = spec.q_home
            stop = threading.Event()

            def states() -> None:  # the follower at home, where the emulated Gellos are held (aligned)
                while not stop.is_set():
                    state_pub.put(JointState(time.time_ns(), spec.joint_names, q, np.zeros_like(q), np.zeros_like(q), np.zeros(2)))
                    time.sleep(0.01)

            th = threading.Thread(target=states, daemon=True)
            th.start()
            leader_cfg = LeaderNodeConfig(rid, "gello", {"config": configs, "port": emu.port}, rate_hz,
                                          teleop=teleop if in_process else None)
            procs["leader"] = spawn_process(run_leader_node, leader_cfg, bus=bus, ready=ready["leader"], name="dfmp-leader-bench")
            bproc.wait_ready(procs, ready, 120.0, CollectError)
            time.sleep(1.5)  # discovery, alignment check, ramp
            window[0] = True
            time.sleep(seconds)
            window[0] = False
            stop.set()
            th.join(1.0)
    finally:
        stop_processes(list(procs.values()))
    st = np.sort(np.asarray(leader_stamps))
    live_hz = (len(st) - 1) * 1e9 / (st[-1] - st[0]) if len(st) > 1 else 0.0
    how = "bridge in the leader process (dfmp collect)" if in_process else "leader node -> teleop node (two hops)"
    nan = float("nan")
    return [
        row(B, f"live bimanual leader node rate ({rate_hz:g} Hz asked, two buses), {how}", live_hz, "Hz per bus", ">= 200"),
        row(B, f"live bimanual leader -> command latency p50, {how}", pct(lat, 50) if lat else nan, "ms"),
        row(B, f"live bimanual leader -> command latency p99, {how}", pct(lat, 99) if lat else nan, "ms",
            "<= 2" if in_process else ""),
        row(B, f"leader read -> its leader message here p50, {how}", pct(leader_lat, 50) if leader_lat else nan, "ms"),
        row(B, f"leader read -> its leader message here p99, {how}", pct(leader_lat, 99) if leader_lat else nan, "ms"),
        row(B, f"live bimanual commands received, {how}", len(lat), "msgs", f"~{int(rate_hz * seconds)}"),
    ]


def run() -> list[dict]:
    out = bench_clearance() + bench_safety_filter()
    try:
        out += bench_live_leader()
    except ImportError:  # no dynamixel-sdk
        pass
    return out


if __name__ == "__main__":
    for r in run():
        print(r)
