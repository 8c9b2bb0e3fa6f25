"""Sim benchmarks: lock-step physics speed (× real time), IK solve time, offscreen render time per camera.

- "lock-step sim speed": the pick_place scene stepped with ``step_control`` (17 physics steps per
  30 Hz tick), state only, targets changing every tick — simulated time / wall time.
- "driver-style stepping": one ``step()`` call per 2 ms physics step (what the sim driver does).
- "expert rollout": a whole scripted pick_place episode, IK and task monitors included.
- "bimanual expert": scripted cup_stack episodes on the two-arm robots (IK for both arms): simulated
  time / wall time, success and the rarer mode's share (20 seeds; the issue's 100-seed figure is
  ``dfmp sim expert --task cup_stack --robot panda_bimanual --episodes 100 --json``).
- "IK solve (tracking)": one ``IKSolver.solve`` for a target 3-5 mm / ≤ 0.6° from the last answer
  (the 30 Hz expert / EE-space controller case); "IK solve (cold)": targets from random
  configurations ±0.6 rad around home, started from home.
- "render": one frame of one camera, 96×96 and 320×240 (EGL on the CPU here).
"""

from __future__ import annotations

import time

import numpy as np

from dfmp.bench._util import pct, quick, row


def _speed(robot: str) -> list[dict]:
    from dfmp.sim.rollout import rollout
    from dfmp.sim.tasks import make_task

    task = make_task("pick_place", robot=robot)
    w = task.world
    spec = task.robot
    ticks = 150 if quick() else 1500
    rng = np.random.default_rng(0)
    targets = spec.q_home + 0.1 * np.sin(np.linspace(0, 6, ticks))[:, None] * rng.uniform(0.5, 1.0, spec.n_joints)
    task.reset(0)
    t0 = time.perf_counter()
    for k in range(ticks):
        w.step_control(targets[k], [0.0], 17)
    wall = time.perf_counter() - t0
    sim_s = ticks * 17 * w.dt_s
    task.reset(0)
    steps = ticks * 17 // 4
    t0 = time.perf_counter()
    for k in range(steps):
        w.set_targets(targets[k // 17 % ticks], [0.0])
        w.step()
    wall_step = time.perf_counter() - t0
    n_ep = 2 if quick() else 10
    t0 = time.perf_counter()
    eps = [rollout(task, task.expert, seed=s) for s in range(n_ep)]
    wall_ep = time.perf_counter() - t0
    sim_ep = sum(r.steps for r in eps) / 30.0
    return [
        row("sim", f"lock-step sim speed, {robot} pick_place, state only", sim_s / wall, "x real time", ">= 20"),
        row("sim", f"driver-style stepping (1 step/call), {robot}", steps * w.dt_s / wall_step, "x real time"),
        row("sim", f"expert rollout incl. IK, {robot} pick_place", sim_ep / wall_ep, "x real time"),
    ]


def _bimanual(robot: str) -> list[dict]:
    from dfmp.sim.rollout import rollout
    from dfmp.sim.tasks import make_task

    task = make_task("cup_stack", robot=robot)
    n_ep = 4 if quick() else 20  # seeds 0-3 already show both modes
    t0 = time.perf_counter()
    eps = [rollout(task, task.expert, seed=s) for s in range(n_ep)]
    wall = time.perf_counter() - t0
    task.close()
    rare = min(sum(r.mode == m for r in eps) for m in task.modes) / n_ep
    return [
        row("sim", f"expert rollout incl. IK, {robot} cup_stack", sum(r.steps for r in eps) / 30.0 / wall, "x real time"),
        row("sim", f"expert success, {robot} cup_stack, {n_ep} seeds", 100.0 * sum(r.success for r in eps) / n_ep, "%", ">= 95"),
        row("sim", f"rarer mode's share, {robot} cup_stack, {n_ep} seeds", 100.0 * rare, "%", ">= 30"),
    ]


def _ik(robot: str) -> list[dict]:
    from dfmp.robots.ik import IKSolver
    from dfmp.robots.kinematics import Kinematics, matrix_to_pose
    from dfmp.robots.spec import get_robot_spec

    spec = get_robot_spec(robot)
    kin, ik = Kinematics(spec), IKSolver(spec)
    n = 100 if quick() else 1000
    q = spec.q_home.copy()
    T0 = kin.fk_matrices(q)[0]
    times, iters = [], []
    for k in range(1, n + 1):
        # A bounded 30 Hz path: 10 cm circle, 5 cm up/down, ±0.3 rad yaw (≈ 3-5 mm and ≈ 0.6° per tick).
        a = k / 30.0
        T = T0.copy()
        T[:3, 3] += [0.1 * (np.cos(a) - 1), 0.1 * np.sin(a), 0.05 * np.sin(0.7 * a)]
        c, s_ = np.cos(0.3 * np.sin(a)), np.sin(0.3 * np.sin(a))
        T[:3, :3] = T0[:3, :3] @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
        t0 = time.perf_counter()
        res = ik.solve_full(q, matrix_to_pose(T))
        times.append(time.perf_counter() - t0)
        iters.append(res.iterations[0])
        q = res.q
    rng = np.random.default_rng(0)
    cold = []
    for _ in range(n // 10):
        target = kin.fk(np.clip(spec.q_home + rng.uniform(-0.6, 0.6, spec.n_joints), spec.q_min, spec.q_max))
        t0 = time.perf_counter()
        ik.solve_full(spec.q_home, target)
        cold.append(time.perf_counter() - t0)
    return [
        row("sim", f"IK solve (tracking), {robot}, mean", float(np.mean(times)) * 1e3, "ms", "<= 0.5"),
        row("sim", f"IK solve (tracking), {robot}, p99", pct(times, 99), "ms"),
        row("sim", f"IK iterations (tracking), {robot}, mean", float(np.mean(iters)), "iterations"),
        row("sim", f"IK solve (cold, random target), {robot}, mean", float(np.mean(cold)) * 1e3, "ms"),
    ]


def _render() -> list[dict]:
    from dfmp.sim.tasks import make_task

    rows = []
    n = 5 if quick() else 30
    task = make_task("pick_place", robot="panda", cameras=("front", "wrist"))
    task.reset(0)
    for h, w in ((96, 96), (240, 320)):
        for cam in ("front", "wrist"):
            task.world.render(cam, (h, w))  # warm-up: context and buffers
            t0 = time.perf_counter()
            for _ in range(n):
                task.world.render(cam, (h, w))
            rows.append(row("sim", f"render {cam} {w}x{h}", (time.perf_counter() - t0) / n * 1e3, "ms/frame"))
    task.close()
    return rows


def run() -> list[dict]:
    rows: list[dict] = []
    for robot in ("ur5", "panda"):
        rows += _speed(robot)
    for robot in ("ur5_bimanual", "panda_bimanual"):
        rows += _bimanual(robot)
    for robot in ("ur5", "panda"):
        rows += _ik(robot)
    rows += _render()
    return rows


if __name__ == "__main__":
    for r in run():
        print(r)
