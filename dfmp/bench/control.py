"""Control-path benchmarks: ruckig update time (UR5 6 DoF, Panda 7 DoF), safety filter per cycle,
SafeDriver cycle (safety + ruckig + sample check + backend) with the kinematic and the MuJoCo
sim backends, tracking error of a 30 Hz stream with and without velocity feed-forward, and the
live servo thread's jitter and overruns at 500 Hz (UR5) and 1 kHz (Panda)."""

from __future__ import annotations

import time

import numpy as np

from dfmp.bench._util import pct, quick, row


def _stream(robot, clock, cycles: int, every: int, rng: np.random.Generator) -> np.ndarray:
    """Drive ``robot`` lock-step with a jumpy target every ``every`` cycles; per-cycle wall time [s]."""
    from dfmp.robots.driver import period_ns

    spec = robot.spec
    dt = period_ns(robot.rate_hz)
    out = np.empty(cycles)
    q = spec.q_home.copy()
    for k in range(cycles):
        if k % every == 0:
            q = np.clip(q + rng.normal(0, 0.1, spec.n_joints), spec.q_min, spec.q_max)
            robot.command(q, np.array([rng.random()]))
        t0 = time.perf_counter()
        robot.step()
        out[k] = time.perf_counter() - t0
        clock.advance_ns(dt)
    return out


def bench_ruckig() -> list[dict]:
    from dfmp.robots.interpolator import JointInterpolator
    from dfmp.robots.spec import get_robot_spec

    rows = []
    n = 2_000 if quick() else 20_000
    for robot in ("ur5", "panda"):
        spec = get_robot_spec(robot)
        interp = JointInterpolator(spec)
        interp.reset(spec.q_home)
        rng = np.random.default_rng(0)
        plan, cont = [], []
        for k in range(n):
            replan = k % 17 == 0  # a new 30 Hz target every 17 cycles at 500 Hz
            if replan:
                interp.set_target(np.clip(spec.q_home + rng.normal(0, 0.3, spec.n_joints), spec.q_min, spec.q_max))
            t0 = time.perf_counter()
            out = interp.update()
            (plan if out.new_calculation else cont).append(time.perf_counter() - t0)
        rows += [
            row("control", f"ruckig update with replanning ({spec.n_joints} DoF) p50", pct(plan, 50, 1e6), "us", "≤ 30 us"),
            row("control", f"ruckig update with replanning ({spec.n_joints} DoF) p99", pct(plan, 99, 1e6), "us"),
            row("control", f"ruckig update, sampling only ({spec.n_joints} DoF) p50", pct(cont, 50, 1e6), "us"),
        ]
    return rows


def bench_safety() -> list[dict]:
    from dfmp.robots.safety import Command, SafetyLayer
    from dfmp.robots.spec import get_robot_spec

    spec = get_robot_spec("panda")
    layer = SafetyLayer(spec)
    layer.reset(spec.q_home)
    n = 5_000 if quick() else 50_000
    with_cmd, without = [], []
    q = spec.q_home
    g = np.array([0.5])
    for k in range(n):
        t_ns = k * 1_000_000
        cmd = Command(q, g, t_ns) if k % 33 == 0 else None
        t0 = time.perf_counter()
        layer.filter(t_ns, cmd)
        layer.limit_sample(q, q)
        (with_cmd if cmd is not None else without).append(time.perf_counter() - t0)
    return [
        row("control", "safety filter + sample check per cycle (7 DoF) p50", pct(without, 50, 1e6), "us"),
        row("control", "safety filter with a new command (7 DoF) p50", pct(with_cmd, 50, 1e6), "us"),
    ]


def bench_wrapper() -> list[dict]:
    from dfmp.clock import SimClock
    from dfmp.robots.driver import SafeDriver, make_driver
    from dfmp.robots.spec import get_robot_spec

    rows = []
    n = 2_000 if quick() else 10_000
    for robot in ("ur5", "panda"):
        clock = SimClock()
        drv = SafeDriver(make_driver("kinematic", robot=robot), clock=clock)
        drv.connect()
        t = _stream(drv, clock, n, 17, np.random.default_rng(1))
        rows.append(row("control", f"SafeDriver cycle, kinematic backend ({robot}) p50", pct(t, 50, 1e6), "us"))
        rows.append(row("control", f"SafeDriver cycle, kinematic backend ({robot}) p99", pct(t, 99, 1e6), "us"))
    try:
        from dfmp.sim.scene import build_scene
        from dfmp.sim.world import SimWorld
    except ImportError:
        return rows
    for robot in ("ur5", "panda"):
        spec = get_robot_spec(robot)
        world = SimWorld(build_scene(spec).compile(), spec)
        world.reset()
        clock = SimClock()
        drv = SafeDriver(make_driver("sim", world=world), clock=clock)
        drv.connect()
        t = _stream(drv, clock, n, 17, np.random.default_rng(2))
        rows.append(row("control", f"SafeDriver cycle incl. 1 mj_step, sim backend ({robot}) p50", pct(t, 50, 1e6), "us"))
        rows.append(
            row("control", f"SafeDriver + sim lock-step speed ({robot})", 0.002 / float(np.mean(t)), "x real time")
        )
    return rows


def bench_tracking() -> list[dict]:
    """Mean |error| [rad] following a 0.5 Hz, 0.4 rad sine streamed at 30 Hz, with and without feed-forward."""
    from dfmp.clock import SimClock
    from dfmp.robots.driver import SafeDriver, make_driver, period_ns
    from dfmp.robots.safety import SafetyConfig

    rows = []
    for robot in ("ur5", "panda"):
        for gap, label in ((0.0, "targets reached at rest"), (0.1, "velocity feed-forward")):
            clock = SimClock()
            drv = SafeDriver(make_driver("kinematic", robot=robot), SafetyConfig(feedforward_gap_s=gap), clock=clock)
            drv.connect()
            home, every, dt = drv.spec.q_home, int(round(drv.rate_hz / 30)), period_ns(drv.rate_hz)
            err = []
            for k in range(int(3 * drv.rate_hz)):
                t = clock.now_ns() * 1e-9
                if k % every == 0:
                    drv.command(home + 0.4 * np.sin(np.pi * t))
                q = drv.step().q_sent
                if t > 1.0:
                    err.append(np.abs(q - home - 0.4 * np.sin(np.pi * t)).mean())
                clock.advance_ns(dt)
            rows.append(row("control", f"30 Hz sine tracking error ({robot}, {label})", float(np.mean(err)), "rad"))
    return rows


def bench_live_rate() -> list[dict]:
    from dfmp.robots.driver import SafeDriver, make_driver

    rows = []
    seconds = 1.0 if quick() else 3.0
    for robot in ("ur5", "panda"):
        drv = SafeDriver(make_driver("kinematic", robot=robot))
        with drv:
            drv.start()
            t_end = time.monotonic() + seconds
            k = 0
            while time.monotonic() < t_end:
                drv.command(drv.spec.q_home + 0.2 * np.sin(k / 30.0), np.array([0.0]))
                k += 1
                time.sleep(1 / 30)
            drv.stop()
            st = drv.rate_stats()
        rows += [
            row("control", f"live servo thread {st.hz:g} Hz ({robot}): jitter p99", st.jitter_p99_ms, "ms"),
            row("control", f"live servo thread {st.hz:g} Hz ({robot}): overruns", 100.0 * st.overruns / max(st.cycles, 1), "%"),
        ]
    return rows


def run() -> list[dict]:
    return bench_ruckig() + bench_safety() + bench_wrapper() + bench_tracking() + bench_live_rate()
