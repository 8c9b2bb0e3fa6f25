"""SafeDriver in front of the sim backend, against the real MuJoCo world (lock-step, SimClock)."""

from __future__ import annotations

import numpy as np
import pytest

from dfmp.clock import SimClock
from dfmp.robots.driver import DriverError, SafeDriver, make_driver, period_ns
from dfmp.robots.drivers.sim import SimDriver
from dfmp.robots.safety import SafetyConfig, SafetyStatus
from dfmp.robots.spec import get_robot_spec
from dfmp.sim.scene import build_scene
from dfmp.sim.world import SimWorld


class Recorder:
    """Records what reached the world's actuators, one row per physics step."""

    def __init__(self) -> None:
        self.targets: list[np.ndarray] = []
        self.measured: list[np.ndarray] = []

    def __call__(self, world: SimWorld) -> None:
        self.targets.append(world.q_target.copy())
        self.measured.append(world.q())


@pytest.fixture(params=["ur5", "panda"])
def sim_robot(request) -> tuple[SafeDriver, SimWorld, Recorder, SimClock]:
    spec = get_robot_spec(request.param)
    world = SimWorld(build_scene(spec).compile(), spec)
    world.reset()
    rec = Recorder()
    world.add_monitor(rec)
    clock = SimClock(0)
    robot = SafeDriver(make_driver("sim", world=world), SafetyConfig(watchdog_timeout_s=0.1), clock=clock)
    robot.connect()
    return robot, world, rec, clock


def drive(robot: SafeDriver, clock: SimClock, seconds: float, target=None, every: int = 17) -> list:
    out = []
    for k in range(int(seconds * robot.rate_hz)):
        if target is not None and k % every == 0:
            q, g = target(k)
            robot.command(q, g)
        out.append(robot.step())
        clock.advance_ns(period_ns(robot.rate_hz))
    return out


def test_sim_driver_refuses_nan_clamps_and_holds_on_a_stale_stream(sim_robot) -> None:
    robot, world, rec, clock = sim_robot
    spec = robot.spec
    assert robot.rate_hz == 500.0 and world.dt_s == 0.002
    rng = np.random.default_rng(2)
    goal = spec.q_home.copy()
    goal[0] = spec.q_max[0] + 1.0  # beyond the first joint's limit

    def target(k: int):
        q = goal + rng.normal(0, 0.05, spec.n_joints)
        if k % 3 == 0:
            q[-1] = np.nan
        return q, np.array([1.0])

    cycles = drive(robot, clock, 1.0, target)
    statuses = {c.safety.status for c in cycles}
    assert SafetyStatus.REJECTED in statuses and SafetyStatus.CLAMPED in statuses
    tg = np.array(rec.targets)
    assert len(tg) == 500 and np.all(np.isfinite(tg))  # no NaN reached the actuators
    assert np.all(tg >= spec.q_min) and np.all(tg <= spec.q_max)
    v = np.diff(tg, axis=0) / 0.002
    a = np.diff(v, axis=0) / 0.002
    assert np.all(np.abs(v) <= spec.v_max * (1 + 1e-5))
    assert np.all(np.abs(a) <= spec.a_max * (1 + 1e-3) + 1e-6)
    # the watchdog: silence -> decelerate and hold; the physical arm comes to rest
    cycles = drive(robot, clock, 1.0)
    assert cycles[-1].safety.status is SafetyStatus.STALE
    tail = np.array(rec.targets[-100:])
    np.testing.assert_allclose(tail, tail[:1].repeat(100, 0), atol=1e-12)
    assert np.abs(world.joint_state().velocity).max() < 0.05
    np.testing.assert_allclose(world.q(), tail[-1], atol=0.02)  # the position servo tracks the held target


def test_sim_driver_estop_latches_against_the_world(sim_robot) -> None:
    robot, world, rec, clock = sim_robot
    spec = robot.spec
    drive(robot, clock, 0.3, lambda k: (spec.q_home + 0.4, None))
    robot.estop("test")
    cycles = drive(robot, clock, 0.8, lambda k: (spec.q_home - 0.4, None))
    assert all(c.safety.status is SafetyStatus.ESTOP for c in cycles)
    tail = np.array(rec.targets[-100:])
    np.testing.assert_allclose(tail, tail[:1].repeat(100, 0), atol=1e-12)
    assert robot.read_state().stamp_ns == world.time_ns - 2_000_000  # read at the start of the last cycle


def test_sim_driver_can_stamp_states_with_another_clock() -> None:
    spec = get_robot_spec("ur5")
    world = SimWorld(build_scene(spec).compile(), spec)
    world.reset()
    clock = SimClock(123_456_789)
    drv = SimDriver(world, clock=clock)
    drv.connect()
    drv.command(spec.q_home, np.zeros(1))
    assert world.time_ns == 2_000_000 and drv.read_state().stamp_ns == 123_456_789


def test_sim_driver_needs_a_world_with_the_documented_methods() -> None:
    with pytest.raises(DriverError, match="lacks"):
        SimDriver(object())
