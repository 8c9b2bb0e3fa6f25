"""The composite driver (one backend per arm, each on its own host) against the ur-rtde / panda-python fakes."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_robots_drivers import FakeArm, fake_panda_py, fake_ur_rtde  # noqa: E402

from dfmp.clock import SimClock  # noqa: E402
from dfmp.robots.driver import DriverError, SafeDriver, driver_class, make_driver, period_ns  # noqa: E402
from dfmp.robots.drivers.composite import CompositeDriver, host_option, parse_hosts  # noqa: E402
from dfmp.robots.models.ur5 import ur5_arm  # noqa: E402
from dfmp.robots.safety import SafetyConfig, SafetyStatus  # noqa: E402
from dfmp.robots.spec import RobotSpec, get_robot_spec  # noqa: E402

UR5_PAIR = RobotSpec("ur5_pair", (ur5_arm("left/", (0.0, 0.4, 0.0)), ur5_arm("right/", (0.0, -0.4, 0.0))))


def estoppable_rtde(arm: FakeArm, pressed: dict) -> object:
    """ur-rtde fake whose servoJ is refused (returns False, as ur-rtde does) while the arm's e-stop is pressed."""
    api = fake_ur_rtde(arm)

    class Control(api.control):
        def servoJ(self, q, speed, acceleration, time, lookahead_time, gain):  # noqa: A002 (ur-rtde's name)
            if pressed["on"]:
                arm.record("servoJ_refused")
                return False
            return super().servoJ(q, speed, acceleration, time, lookahead_time, gain)

    return type(api)(control=Control, receive=api.receive)


def step_n(robot: SafeDriver, clock: SimClock, n: int, q=None, g=None) -> list:
    out = []
    for _ in range(n):
        if q is not None:
            robot.command(q, g)
        out.append(robot.step())
        clock.advance_ns(period_ns(robot.rate_hz))
    return out


def test_two_pandas_each_on_its_host_one_state_one_stamp() -> None:
    spec = get_robot_spec("panda_bimanual")
    left, right = FakeArm(spec.q_home[:7]), FakeArm(spec.q_home[7:])
    drv = make_driver("panda_bimanual", host=["left=172.16.0.2", "right=172.16.1.2"],
                      arm_kwargs={"left": {"api": fake_panda_py(left)}, "right": {"api": fake_panda_py(right)}})
    assert isinstance(drv, CompositeDriver) and driver_class("panda_bimanual") is CompositeDriver
    clock = SimClock(0)
    robot = SafeDriver(drv, SafetyConfig(watchdog_timeout_s=1.0), clock=clock)
    with robot:
        assert [c[2] for c in left.calls if c[1] == "Panda"] == [("172.16.0.2",)]
        assert [c[2] for c in right.calls if c[1] == "Panda"] == [("172.16.1.2",)]
        target = spec.q_home.copy()
        target[0] += 0.05   # left base turns outward (+y side), right wrist turns: both clear of each other
        target[13] -= 0.05
        step_n(robot, clock, 400, target, np.array([0.0, 1.0]))
        st = robot.read_state()
    assert robot.rate_hz == 1000.0 and st.names == spec.joint_names and st.position.shape == (14,)
    np.testing.assert_allclose(left.q, target[:7], atol=1e-6)  # each arm got its own slice
    np.testing.assert_allclose(right.q, target[7:], atol=1e-6)
    np.testing.assert_allclose(st.position, np.r_[left.q, right.q], atol=1e-3)
    assert {c[1] for c in left.calls} >= {"stop_controller"} and {c[1] for c in right.calls} >= {"stop_controller"}


def test_an_estop_of_one_ur5_holds_both_and_latches() -> None:
    left, right = FakeArm(UR5_PAIR.q_home[:6]), FakeArm(UR5_PAIR.q_home[6:])
    pressed = {"on": False}
    drv = CompositeDriver(spec=UR5_PAIR, host={"left": "10.0.0.2", "right": "10.0.0.3"},
                          arm_kwargs={"left": {"rtde": estoppable_rtde(left, pressed)}, "right": {"rtde": fake_ur_rtde(right)}})
    clock = SimClock(0)
    robot = SafeDriver(drv, SafetyConfig(watchdog_timeout_s=1.0, collision=False), clock=clock)
    robot.connect()
    target = UR5_PAIR.q_home + 0.3
    step_n(robot, clock, 50, target)
    assert np.abs(right.qd).max() > 0.1  # the right arm is moving
    pressed["on"] = True  # the left arm's e-stop: its controller refuses servoJ
    with pytest.raises(DriverError, match="arm 'left'.*servoJ refused 25 targets in a row.*every arm is told to hold"):
        step_n(robot, clock, 100, target)
    assert drv.fault is not None and "left" in drv.fault
    assert right.count("servoStop") >= 1 and left.count("servoStop") >= 1  # both held
    assert np.abs(right.qd).max() == 0.0
    n_right = right.count("servoJ")
    with pytest.raises(DriverError, match="faulted"):
        step_n(robot, clock, 5, target)  # the fault stays latched: no arm is servoed any more
    assert right.count("servoJ") == n_right
    robot.close()
    assert right.count("disconnect_control") == 1 and left.count("disconnect_control") == 1


def test_a_franka_reflex_on_one_arm_holds_the_other_at_once() -> None:
    spec = get_robot_spec("panda_bimanual")
    left, right = FakeArm(spec.q_home[:7]), FakeArm(spec.q_home[7:])
    api_l = fake_panda_py(left)
    calls = {"n": 0}

    class ReflexController(api_l.joint_position_controller):
        def set_control(self, position, velocity):
            calls["n"] += 1
            if calls["n"] > 20:
                raise RuntimeError("libfranka: cartesian_reflex")
            super().set_control(position, velocity)

    drv = CompositeDriver(host="left=172.16.0.2,right=172.16.1.2", arm_kwargs={
        "left": {"api": type(api_l)(api_l.panda, ReflexController, api_l.gripper)}, "right": {"api": fake_panda_py(right)}})
    clock = SimClock(0)
    robot = SafeDriver(drv, SafetyConfig(watchdog_timeout_s=1.0), clock=clock)
    robot.connect()
    with pytest.raises(DriverError, match="arm 'left': command failed: libfranka: cartesian_reflex"):
        step_n(robot, clock, 40, spec.q_home + 0.02)
    last = [c for c in right.calls if c[1] == "set_control"][-1]
    np.testing.assert_array_equal(last[2][1], np.zeros(7))  # the right arm's last target: hold (zero velocity)
    robot.close()


def test_estop_of_the_composite_holds_every_arm() -> None:
    left, right = FakeArm(UR5_PAIR.q_home[:6]), FakeArm(UR5_PAIR.q_home[6:])
    drv = CompositeDriver(spec=UR5_PAIR, host=["left=10.0.0.2", "right=10.0.0.3"],
                          arm_kwargs={"left": {"rtde": fake_ur_rtde(left)}, "right": {"rtde": fake_ur_rtde(right)}})
    clock = SimClock(0)
    robot = SafeDriver(drv, SafetyConfig(watchdog_timeout_s=1.0, collision=False), clock=clock)
    robot.connect()
    step_n(robot, clock, 50, UR5_PAIR.q_home + 0.3)
    robot.estop("left operator pressed the bus e-stop")
    cycles = step_n(robot, clock, 300, UR5_PAIR.q_home + 0.3)
    assert all(c.safety.status is SafetyStatus.ESTOP for c in cycles)
    for arm in (left, right):
        tail = arm.servo_targets()[-50:]
        np.testing.assert_allclose(tail, tail[:1].repeat(50, 0), atol=1e-12)  # both at rest
    robot.close()


def test_a_second_arm_that_does_not_connect_closes_the_first() -> None:
    left, right = FakeArm(UR5_PAIR.q_home[:6]), FakeArm(UR5_PAIR.q_home[6:])
    drv = CompositeDriver(spec=UR5_PAIR, host={"left": "10.0.0.2", "right": "10.0.0.254"},  # nobody at .254
                          arm_kwargs={"left": {"rtde": fake_ur_rtde(left)}, "right": {"rtde": fake_ur_rtde(right)}})
    with pytest.raises(DriverError, match="arm 'right' did not connect: cannot connect to the UR5 at 10.0.0.254"):
        drv.connect()
    assert left.count("disconnect_control") == 1


def test_hosts_are_one_per_arm() -> None:
    spec = get_robot_spec("panda_bimanual")
    assert parse_hosts(["left=1.1.1.1", "right=2.2.2.2"], spec) == {"left": "1.1.1.1", "right": "2.2.2.2"}
    assert parse_hosts("right=2.2.2.2, left=1.1.1.1", spec) == {"left": "1.1.1.1", "right": "2.2.2.2"}
    for bad, msg in ((["left=1.1.1.1"], r"no --host for \['right'\]"), (["left=1", "right=2", "middle=3"], "unknown arm"),
                     (["left=1.1.1.1", "right=1.1.1.1"], "same --host"), (["1.1.1.1"], "ARM=VALUE"),
                     (["left=1", "left=2"], "two --host")):
        with pytest.raises(DriverError, match=msg):
            parse_hosts(bad, spec)
    assert host_option(["10.0.0.2"], get_robot_spec("ur5")) == "10.0.0.2"
    assert host_option([], spec) is None
    with pytest.raises(DriverError, match="one arm"):
        host_option(["left=1", "right=2"], get_robot_spec("ur5"))
    with pytest.raises(DriverError, match="several arms"):
        CompositeDriver("ur5", host="x=1")
