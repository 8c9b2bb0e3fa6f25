"""Keyboard and SpaceMouse leaders drive the sim UR5's TCP through mink IK, from recorded input events,
with the teleop bridge and the robot's safety layer in between (lock-step, sim time). The SpaceMouse is read
through the real pyspacemouse over a fake of its HID layer (recorded HID reports, ``_fake_hid.py``)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from dfmp.clock import SimClock
from dfmp.collect.errors import LeaderError
from dfmp.collect.keyboard import EPISODE_KEYS, KeyDecoder
from dfmp.collect.leaders import LEADERS, make_leader
from dfmp.collect.leaders.keyboard import GRIPPER_KEYS, KEYMAP, KeyboardSource, key_motion
from dfmp.collect.leaders.spacemouse import SpaceMouseSource
from dfmp.collect.teleop import TeleopBridge, TeleopConfig, TeleopPhase
from dfmp.robots.kinematics import Kinematics
from dfmp.sim.rollout import (  # the lock-step sim wiring (collect --fast, eval --robot-path)
    WorldClock,
    sim_robot,
)
from dfmp.sim.tasks import make_task

sys.path.insert(0, str(Path(__file__).parent))
from _fake_hid import HidRecording, use_fake_hid  # noqa: E402
from _fake_joystick import JoystickRecording  # noqa: E402

TICK_NS = 33_333_333


@pytest.fixture
def hid(tmp_path, monkeypatch) -> HidRecording:
    """One SpaceNavigator plugged in, replaying the reports the test sends."""
    pytest.importorskip("pyspacemouse")
    rec = HidRecording(tmp_path)
    use_fake_hid(monkeypatch, rec)
    return rec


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
    leader.align(world.joint_state().position, world.joint_state().gripper)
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


def test_the_end_effector_leaders_are_registered():
    assert {"keyboard", "spacemouse", "gamepad"} <= set(LEADERS.names())


def test_keys_map_to_steps_and_episode_keys_stay_free():
    assert key_motion("i", 0.01, 0.1).translate == (0.01, 0.0, 0.0)
    assert key_motion("O", 0.01, 0.1).translate == (0.0, 0.0, -0.01)
    assert key_motion("r", 0.01, 0.1).rotate == (0.0, 0.0, 0.1)
    assert key_motion(" ", 0.01, 0.1).gripper == "toggle"
    assert all(key_motion(k, 0.01, 0.1) is None for k in "ndqND")  # collect's keep / discard / stop
    assert not (set(KEYMAP) | set(GRIPPER_KEYS)) & {k.lower() for k in EPISODE_KEYS}


def test_the_terminal_decoder_drops_escape_sequences_whole_even_split_across_reads():
    dec = KeyDecoder()
    # left arrow (ESC [ D) must not read as "d" (discard); F1 (ESC O P), Alt-x, Ctrl-C, a 2-byte character split
    assert dec.feed(b"i\x1b[Dk\x1bOPu\x1bx\x03") == "iku"
    assert dec.feed(b"\x1b[1;") == "" and dec.feed(b"5Aj\xc3") == "j" and dec.feed(b"\xa9n") == "\u00e9n"
    assert dec.dropped == 5


def test_keyboard_key_presses_move_the_sim_tcp_by_their_steps(sim):
    task, robot = sim
    leader = make_leader("keyboard", robot="ur5", step_m=0.005, clock=WorldClock(task.world))

    def keys(k):
        if k == 3:
            assert leader.feed_keys("iiiiiiii") == 8  # 8 x 5 mm along +x
        if k == 30:
            assert leader.feed_keys("uuuu xz") == 5  # 4 x 5 mm up, toggle the gripper (closed), two unbound keys
    run = drive(task, robot, leader, ticks=75, before_tick=keys)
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
    leader = make_leader("keyboard", robot="ur5", step_rad=0.05, clock=WorldClock(task.world))
    leader.feed_keys("rrrr")  # 4 x 0.05 rad about the base z axis
    run = drive(task, robot, leader, ticks=40)
    R0, R1 = Rotation(run["start"][3:]), Rotation(run["end"][3:])
    d = R1 @ R0.T  # the rotation applied, in the base frame
    assert np.arctan2(d[1, 0], d[0, 0]) == pytest.approx(0.2, abs=0.02)
    assert run["end"][:3] == pytest.approx(run["start"][:3], abs=0.003)


def test_spacemouse_deflection_moves_the_tcp_at_its_speed_and_buttons_work_the_gripper(sim, hid):
    task, robot = sim
    leader = make_leader("spacemouse", robot="ur5", speed_mps=0.1, clock=WorldClock(task.world))

    def reports(k):  # what the device sends before each control tick
        if k == 2:
            hid.send(hid.push(left=0.5, up=0.02))  # half deflection to the left (+y); the 2 % up is inside the deadband
        if k == 32:
            hid.send(hid.push(), hid.buttons(left=True))  # released; the left button closes the gripper
        if k == 34:
            hid.send(hid.buttons())
    run = drive(task, robot, leader, ticks=56, before_tick=reports)
    moved = run["end"][:3] - run["start"][:3]
    assert moved == pytest.approx([0.0, 0.050, 0.0], abs=0.004)  # 0.5 x 0.1 m/s x 30 ticks / 30 Hz
    assert leader.gripper == 1.0 and run["gripper"] > 0.5
    assert leader.source.reports == 4


def test_a_burst_of_reports_is_drained_in_one_read(sim, hid):
    task, _ = sim
    clock = SimClock()
    leader = make_leader("spacemouse", robot="ur5", clock=clock)
    with leader:
        hid.send(*[hid.push(left=0.1 * i) for i in range(10)])  # ten reports between two reads
        leader.read()
        clock.advance_ns(TICK_NS)
        leader.read()
    assert leader.source.reports == 10
    assert leader.target[1] - Kinematics(leader.spec).fk(leader.spec.q_home)[0][1] == pytest.approx(0.9 * 0.1 / 30, rel=0.01)


def test_an_unreachable_target_is_pulled_back_and_the_reading_stays_in_the_limits(sim, hid):
    task, _ = sim
    clock = SimClock()
    leader = make_leader("spacemouse", robot="ur5", speed_mps=1.0, clock=clock)
    leader.align(task.world.joint_state().position)
    hid.send(hid.push(away=1.0))
    with leader:
        for _ in range(90):  # 3 s at 1 m/s along +x: far beyond the arm's reach
            reading = leader.read()
            clock.advance_ns(TICK_NS)
            assert np.all(reading.q >= leader.spec.q_min) and np.all(reading.q <= leader.spec.q_max)
    reach = np.linalg.norm(leader.target[:3])
    assert leader.unreachable > 0 and reach < 1.2  # the UR5 reaches ~0.85 m; the target stayed near the arm


def test_gamepad_sticks_move_the_tcp_at_their_speed_and_a_works_the_gripper(sim, tmp_path):
    task, robot = sim
    pad = JoystickRecording(tmp_path / "js0")
    leader = make_leader("gamepad", robot="ur5", device=str(pad.path), speed_mps=0.1, clock=WorldClock(task.world))

    def events(k):
        if k == 2:
            pad.send(pad.stick(1, -0.5), pad.stick(4, 0.1))  # left stick half up (+x); the right one inside the deadband
        if k == 32:
            pad.send(pad.stick(1, 0.0), pad.button(0, True))  # released; A closes the gripper
        if k == 34:
            pad.send(pad.button(0, False), (0x10, 0, 0))  # and an event of no known type (counted)
    run = drive(task, robot, leader, ticks=56, before_tick=events)
    moved = run["end"][:3] - run["start"][:3]
    assert moved == pytest.approx([0.050, 0.0, 0.0], abs=0.004)  # 0.5 x 0.1 m/s x 30 ticks / 30 Hz
    assert leader.gripper == 1.0 and run["gripper"] > 0.5
    js = leader.source.joystick
    assert js.events == 19 + 6 and js.unknown == 1 and js.axes.size == 8 and len(js.buttons) == 11


def test_a_missing_gamepad_is_one_line_that_says_what_to_fix(tmp_path):
    with pytest.raises(LeaderError, match=r"no gamepad at .*js9: plug it in .*or name it with --port"):
        LEADERS.get("gamepad").preflight(LEADERS.get("gamepad").options("ur5", "pick_place", str(tmp_path / "js9")))
    assert LEADERS.get("gamepad").options("ur5", "pick_place", "")["device"] == "/dev/input/js0"


@pytest.mark.parametrize(("plugged", "deny", "error"), [
    (0, False, "no SpaceMouse found: plug it in"),
    (1, True, "hidraw0 cannot be opened .* add the udev rule"),
])
def test_a_missing_or_unreadable_spacemouse_is_one_line_that_says_what_to_fix(tmp_path, monkeypatch, plugged, deny, error):
    pytest.importorskip("pyspacemouse")
    use_fake_hid(monkeypatch, HidRecording(tmp_path, deny=deny, devices=plugged))
    with pytest.raises(LeaderError, match=error) as e:
        LEADERS.get("spacemouse").preflight({"robot": "ur5"})
    assert "\n" not in str(e.value)


def test_bad_inputs_are_refused_with_a_reason(sim, hid):
    with pytest.raises(LeaderError, match="steps must be > 0"):
        KeyboardSource(step_m=0)
    src = SpaceMouseSource()
    src.connect()
    hid.send(b"\x01" + b"\x00\x80" * 3)  # -32768 on every axis: clipped to -1, not an error
    assert src.poll(0)[0].translate == (0.0, 0.0, 0.0)  # the first poll has no dt yet
    with pytest.raises(LeaderError, match="non-finite axes"):
        SpaceMouseSource(device=type("Dev", (), {"read": lambda self: type("S", (), dict(t=1.0, x=float("nan"), y=0, z=0, roll=0, pitch=0, yaw=0))()})()).poll(0)
    hid.paths[0].unlink()  # unplugged: every read fails with a LeaderError (the node counts it and goes on)
    with pytest.raises(LeaderError, match="SpaceMouse read failed .*was it unplugged"):
        src.poll(1)
    src.close()
    with pytest.raises(LeaderError, match="drive one arm"):
        make_leader("keyboard", robot="panda_bimanual")
