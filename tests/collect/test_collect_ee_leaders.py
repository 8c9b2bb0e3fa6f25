"""Keyboard and SpaceMouse leaders drive the sim UR5's TCP through mink IK, from recorded input events,
with the teleop bridge and the robot's safety layer in between (lock-step, sim time)."""

from __future__ import annotations

import os
from collections import namedtuple

import numpy as np
import pytest

from dfmp.clock import SimClock
from dfmp.collect.errors import LeaderError
from dfmp.collect.leaders import LEADERS, make_leader
from dfmp.collect.leaders.keyboard import KeyboardSource, key_motion
from dfmp.collect.leaders.spacemouse import SpaceMouseSource
from dfmp.collect.lockstep import _WorldClock, sim_robot  # the lock-step collector's own sim wiring
from dfmp.collect.teleop import TeleopBridge, TeleopConfig, TeleopPhase
from dfmp.robots.kinematics import Kinematics
from dfmp.sim.tasks import make_task

# the state a pyspacemouse device's read() returns (SpaceMouseState's fields)
SpaceNavigator = namedtuple("SpaceNavigator", ["t", "x", "y", "z", "roll", "pitch", "yaw", "buttons"])
TICK_NS = 33_333_333


class RecordedSpaceMouse:
    """pyspacemouse's ``read()`` boundary, replaying recorded states one per read (the last one repeats)."""

    def __init__(self, states: list[SpaceNavigator]) -> None:
        self.states, self.k = states, 0

    def read(self) -> SpaceNavigator:
        s = self.states[min(self.k, len(self.states) - 1)]
        self.k += 1
        return s


@pytest.fixture
def sim():
    task = make_task("pick_place", robot="ur5")
    task.reset(0)
    robot = sim_robot(task)
    robot.connect()
    return task, robot


def drive(task, robot, leader, ticks: int, before_tick=None) -> dict:
    """Run leader -> teleop bridge -> sim robot for ``ticks`` control ticks; returns the TCP path and gripper."""
    world = task.world
    bridge = TeleopBridge(TeleopConfig(source="teleop"), joint_names=task.robot.joint_names)
    kin = Kinematics(leader.spec)
    leader.align(world.joint_state().position)
    start, t0 = kin.fk(world.joint_state().position)[0], int(world.time_ns)
    with leader:
        for k in range(ticks):
            if before_tick is not None:
                before_tick(k)
            st = world.joint_state()
            out = bridge.step(leader.read(), st.position)
            assert out.phase is not TeleopPhase.REFUSED, out.message
            robot.command(out.command.position, out.command.gripper, out.command.source)
            while world.time_ns < t0 + (k + 1) * TICK_NS:
                robot.step()
        for _ in range(250):  # half a second for the arm to settle on the last target
            robot.step()
    end = kin.fk(world.joint_state().position)[0]
    return {"start": start, "end": end, "gripper": float(world.joint_state().gripper[0])}


def test_both_leaders_are_registered():
    assert {"keyboard", "spacemouse"} <= set(LEADERS.names())


def test_keys_map_to_steps_and_episode_keys_stay_free():
    assert key_motion("i", 0.01, 0.1).translate == (0.01, 0.0, 0.0)
    assert key_motion("O", 0.01, 0.1).translate == (0.0, 0.0, -0.01)
    assert key_motion("r", 0.01, 0.1).rotate == (0.0, 0.0, 0.1)
    assert key_motion(" ", 0.01, 0.1).gripper == "toggle"
    assert all(key_motion(k, 0.01, 0.1) is None for k in "ndq")  # collect's keep / discard / stop


def test_keyboard_key_presses_move_the_sim_tcp_by_their_steps(sim):
    task, robot = sim
    r, w = os.pipe()
    leader = make_leader("keyboard", robot="ur5", fd=r, step_m=0.005, clock=_WorldClock(task.world))

    def keys(k):
        if k == 3:
            os.write(w, b"iiiiiiii")  # 8 x 5 mm along +x
        if k == 30:
            os.write(w, b"uuuu xz")  # 4 x 5 mm up, toggle the gripper (closed), two unbound keys
    try:
        run = drive(task, robot, leader, ticks=75, before_tick=keys)
    finally:
        os.close(r)
        os.close(w)
    moved = run["end"][:3] - run["start"][:3]
    assert moved == pytest.approx([0.040, 0.0, 0.020], abs=0.004)
    assert leader.source.ignored == 2 and leader.gripper == 1.0
    assert run["gripper"] > 0.5  # the sim gripper followed the toggle
    R0, R1 = (Rotation(p[3:]) for p in (run["start"], run["end"]))
    assert np.degrees(np.arccos(np.clip((np.trace(R0.T @ R1) - 1) / 2, -1, 1))) < 2.0  # translation keys keep the orientation


def Rotation(wxyz):  # noqa: N802  a quaternion as its matrix
    from dfmp.robots.kinematics import quat_wxyz_to_mat

    return quat_wxyz_to_mat(np.asarray(wxyz))


def test_rotation_keys_turn_the_tcp_about_its_own_origin(sim):
    task, robot = sim
    r, w = os.pipe()
    leader = make_leader("keyboard", robot="ur5", fd=r, step_rad=0.05, clock=_WorldClock(task.world))
    os.write(w, b"rrrr")  # 4 x 0.05 rad about the base z axis
    try:
        run = drive(task, robot, leader, ticks=40)
    finally:
        os.close(r)
        os.close(w)
    R0, R1 = Rotation(run["start"][3:]), Rotation(run["end"][3:])
    d = R1 @ R0.T  # the rotation applied, in the base frame
    assert np.arctan2(d[1, 0], d[0, 0]) == pytest.approx(0.2, abs=0.02)
    assert run["end"][:3] == pytest.approx(run["start"][:3], abs=0.003)


def test_spacemouse_deflection_moves_the_tcp_at_its_speed_and_buttons_work_the_gripper(sim):
    task, robot = sim
    idle = SpaceNavigator(0, 0, 0, 0, 0, 0, 0, [0, 0])
    push = SpaceNavigator(0, 0.0, 0.5, 0.02, 0, 0, 0, [0, 0])  # half deflection along +y; z inside the deadband
    press = SpaceNavigator(0, 0, 0, 0, 0, 0, 0, [1, 0])
    states = [idle] * 2 + [push] * 30 + [idle, press, press, idle] + [idle] * 20
    leader = make_leader("spacemouse", robot="ur5", device=RecordedSpaceMouse(states), speed_mps=0.1,
                         clock=_WorldClock(task.world))
    run = drive(task, robot, leader, ticks=len(states))
    moved = run["end"][:3] - run["start"][:3]
    assert moved == pytest.approx([0.0, 0.050, 0.0], abs=0.004)  # 0.5 x 0.1 m/s x 30 ticks / 30 Hz
    assert leader.gripper == 1.0 and run["gripper"] > 0.5


def test_an_unreachable_target_is_pulled_back_and_the_reading_stays_in_the_limits(sim):
    task, _ = sim
    far = SpaceNavigator(0, 1.0, 0, 0, 0, 0, 0, [])
    clock = SimClock()
    leader = make_leader("spacemouse", robot="ur5", device=RecordedSpaceMouse([far]), speed_mps=1.0, clock=clock)
    leader.align(task.world.joint_state().position)
    for _ in range(90):  # 3 s at 1 m/s along +x: far beyond the arm's reach
        reading = leader.read()
        clock.advance_ns(TICK_NS)
        assert np.all(reading.q >= leader.spec.q_min) and np.all(reading.q <= leader.spec.q_max)
    reach = np.linalg.norm(leader.target[:3])
    assert leader.unreachable > 0 and reach < 1.2  # the UR5 reaches ~0.85 m; the target stayed near the arm


def test_bad_inputs_are_refused_with_a_reason():
    with pytest.raises(LeaderError, match="steps must be > 0"):
        KeyboardSource(fd=0, step_m=0)
    with pytest.raises(LeaderError, match="non-finite axes"):
        src = SpaceMouseSource(RecordedSpaceMouse([SpaceNavigator(0, float("nan"), 0, 0, 0, 0, 0, [])]))
        src.poll(0)
    with pytest.raises(LeaderError, match="drive one arm"):
        make_leader("keyboard", robot="panda_bimanual", fd=0)
