"""``dfmp collect --leader keyboard|spacemouse|gamepad`` live: real Zenoh, the real sim node, a real terminal.

The collect command runs on a pseudo-terminal (python's ``pty``), as it does for a person at a terminal or over
``ssh -t``; the test types into it. The keyboard's motion keys and the episode key ``n`` go through collect's one
reader of the terminal; the SpaceMouse is read through the real pyspacemouse over recorded HID reports
(``_fake_hid.py``); the gamepad's joystick device is a file of recorded kernel events (``_fake_joystick.py``). The test waits on the robot's state on the bus (events, not sleeps) before the next input,
then checks the recorded episode: the TCP (forward kinematics of the recorded joint states, robot base frame)
moved in the commanded direction, the gripper closed, and the episode was kept.
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dfmp.collect.session import CollectConfig, run_collect

sys.path.insert(0, str(Path(__file__).parent))
from _fake_hid import FAKE_HID_DIR, HidRecording, use_fake_hid  # noqa: E402
from _fake_joystick import JoystickRecording  # noqa: E402

WAIT_S = 180.0  # a failure bound only (startup of four processes on a loaded machine); nothing is timed


class Terminal:
    """``dfmp collect ARGS`` on a pseudo-terminal: what it prints is collected, what is typed reaches its stdin."""

    def __init__(self, args: list[str], env: dict[str, str]) -> None:
        import fcntl
        import struct
        import termios

        master, slave = os.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 200, 0, 0))  # 200 columns: no line is wrapped
        self.master, self.out = master, b""
        self.proc = subprocess.Popen([sys.executable, "-m", "dfmp", "collect", *args], stdin=slave, stdout=slave,
                                     stderr=slave, env=env, start_new_session=True, close_fds=True)
        os.close(slave)

    def pump(self, timeout_s: float = 0.05) -> None:
        if select.select([self.master], [], [], timeout_s)[0]:
            try:
                self.out += os.read(self.master, 65536)
            except OSError:  # the child closed the terminal
                pass

    def wait_for(self, text: bytes) -> None:
        deadline = time.monotonic() + WAIT_S
        while text not in self.out:
            assert self.proc.poll() is None, f"collect exited ({self.proc.returncode}) before {text!r}:\n{self.text()}"
            assert time.monotonic() < deadline, f"no {text!r} from collect:\n{self.text()}"
            self.pump()

    def type(self, keys: bytes) -> None:
        os.write(self.master, keys)

    def finish(self) -> int:
        deadline = time.monotonic() + WAIT_S
        while self.proc.poll() is None:
            assert time.monotonic() < deadline, f"collect did not finish:\n{self.text()}"
            self.pump()
        self.pump(0.0)
        return self.proc.returncode

    def text(self) -> str:
        return self.out.decode(errors="replace")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)
        os.close(self.master)


class Follower:
    """The sim robot's state on the bus, as the TCP position (3,) [m] in its base frame and the gripper."""

    def __init__(self) -> None:
        from dfmp.bus import BusConfig, Node, keys
        from dfmp.messages import JointState
        from dfmp.robots.kinematics import Kinematics
        from dfmp.robots.spec import get_robot_spec

        self.kin = Kinematics(get_robot_spec("ur5"))
        self.last: JointState | None = None
        self.node = Node("teleop-test", kind="tool", robot_id="ur5", config=BusConfig.from_env())
        self.node.__enter__()
        self.node.subscribe(keys.state("ur5"), JointState, lambda m: setattr(self, "last", m))

    def tcp(self) -> np.ndarray:
        return self.kin.fk(self.last.position)[0][:3]

    def wait_until(self, term: Terminal, what: str, ok) -> None:
        deadline = time.monotonic() + WAIT_S
        while self.last is None or not ok(self):
            assert term.proc.poll() is None, f"collect exited before {what}:\n{term.text()}"
            assert time.monotonic() < deadline, f"the sim arm never {what}:\n{term.text()}"
            term.pump()

    def close(self) -> None:
        self.node.__exit__(None, None, None)


def collect_args(out: Path, leader: str, *extra: str) -> list[str]:
    return ["--robot", "ur5", "--sim", "--leader", leader, "--out", str(out), "--cameras", "none",
            "--max-seconds", "600", "--keep-failures", *extra]


def recorded_motion(out: Path, index: int = 0) -> tuple[np.ndarray, float, object]:
    """Kept episode ``index``'s TCP displacement (3,) [m] (first to last recorded state), its last gripper, the episode."""
    from dfmp.collect.episode import read_episode
    from dfmp.collect.mcap_schemas import Stream
    from dfmp.robots.kinematics import Kinematics
    from dfmp.robots.spec import get_robot_spec

    ep = read_episode(out / "episodes" / f"episode_{index:04d}.mcap", cameras=False)
    states = ep.streams[Stream.STATE]
    kin = Kinematics(get_robot_spec("ur5"))
    moved = kin.fk(states[-1].position)[0][:3] - kin.fk(states[0].position)[0][:3]
    return moved, float(states[-1].gripper[0]), ep


def drive(tmp_path: Path, leader: str, env: dict[str, str], steps, *extra: str, episodes: int = 1) -> tuple[list, Terminal]:
    """Run the live collect on a terminal; in each episode, once recording, play ``steps(term, follower, start, i)``
    and keep it with ``n``. Returns each episode's :func:`recorded_motion` and the terminal."""
    out = tmp_path / "out"
    term = Terminal(collect_args(out, leader, "--episodes", str(episodes), *extra), env)
    follower = None
    try:
        for i in range(episodes):
            term.wait_for(f"episode {i} (seed {i}): recording".encode())
            if follower is None:
                follower = Follower()
            seen = follower.node.counters.received
            follower.wait_until(term, "published a state", lambda f, seen=seen: f.node.counters.received > seen + 2)
            steps(term, follower, follower.tcp(), i)
            term.type(b"n")  # keep: an episode key, through the same reader of the terminal
        assert term.finish() == 0, term.text()
    finally:
        if follower is not None:
            follower.close()
        term.close()
    return [recorded_motion(out, i) for i in range(episodes)], term


def test_keyboard_keys_typed_in_the_collect_terminal_drive_the_sim_arm_and_n_keeps_the_episode(tmp_path, private_bus):
    def steps(term: Terminal, f: Follower, start: np.ndarray, episode: int) -> None:
        if episode == 0:
            term.type(b"i" * 10)  # 10 x 5 mm along +x
            f.wait_until(term, "moved 45 mm along +x", lambda f: f.tcp()[0] - start[0] > 0.045)
            term.type(b"\x1b[D uu")  # an arrow key (dropped whole: its final byte is no "d"), the gripper, 2 x 5 mm up
            f.wait_until(term, "closed the gripper and rose", lambda f: f.last.gripper[0] > 0.5 and f.tcp()[2] - start[2] > 0.008)
        else:  # the sim reset the arm; the leader starts from there, not from where episode 0 left it
            term.type(b"llll")  # 4 x 5 mm along -y
            f.wait_until(term, "moved 15 mm along -y", lambda f: start[1] - f.tcp()[1] > 0.015)

    runs, term = drive(tmp_path, "keyboard", dict(os.environ), steps, episodes=2)
    assert b"i/k +x/-x   j/l +y/-y   u/o +z/-z      5 mm a press" in term.out  # the key map, printed at the start
    (moved, gripper, ep), (moved1, gripper1, ep1) = runs
    assert moved == pytest.approx([0.050, 0.0, 0.010], abs=0.006)
    assert gripper > 0.5
    assert moved1 == pytest.approx([0.0, -0.020, 0.0], abs=0.006) and gripper1 < 0.5  # aligned to the reset follower
    assert ep.metadata.leader == "keyboard" and ep.end["verdict"] == ep1.end["verdict"] == "keep"
    from dfmp.collect.mcap_schemas import Stream

    assert {c.source for c in ep.streams[Stream.COMMAND]} == {"teleop"}  # through the teleop bridge and the lease
    assert {m.source for m in ep.streams[Stream.LEADER]} == {"leader:keyboard"}
    assert b"kept 2 episodes" in term.out


def test_spacemouse_hid_reports_drive_the_sim_arm_in_a_live_collect(tmp_path, private_bus, monkeypatch):
    pytest.importorskip("pyspacemouse")
    hid = HidRecording(tmp_path)
    use_fake_hid(monkeypatch, hid)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(FAKE_HID_DIR), *sys.path]))

    def steps(term: Terminal, f: Follower, start: np.ndarray, episode: int) -> None:
        hid.send(hid.push(left=0.5))  # half deflection to the left: +y at 0.05 m/s
        f.wait_until(term, "moved 40 mm along +y", lambda f: f.tcp()[1] - start[1] > 0.040)
        hid.send(hid.push(), hid.buttons(left=True))  # released; the left button closes the gripper
        f.wait_until(term, "closed the gripper", lambda f: f.last.gripper[0] > 0.5)

    [(moved, gripper, ep)], term = drive(tmp_path, "spacemouse", env, steps)
    assert b"0.1 m/s and 0.6 rad/s at full deflection" in term.out
    assert moved[1] > 0.040 and abs(moved[0]) < 0.01 and abs(moved[2]) < 0.01
    assert gripper > 0.5
    assert ep.metadata.leader == "spacemouse" and ep.end["verdict"] == "keep"


def test_gamepad_joystick_events_drive_the_sim_arm_in_a_live_collect(tmp_path, private_bus):
    pad = JoystickRecording(tmp_path / "js0")

    def steps(term: Terminal, f: Follower, start: np.ndarray, episode: int) -> None:
        pad.send(pad.stick(4, -0.5))  # right stick half up: +z at 0.05 m/s
        f.wait_until(term, "rose 40 mm", lambda f: f.tcp()[2] - start[2] > 0.040)
        pad.send(pad.stick(4, 0.0), pad.button(0, True))  # released; A closes the gripper
        f.wait_until(term, "closed the gripper", lambda f: f.last.gripper[0] > 0.5)

    [(moved, gripper, ep)], term = drive(tmp_path, "gamepad", dict(os.environ), steps, "--port", str(pad.path))
    assert b"left stick x / y, right stick z / yaw" in term.out
    assert moved[2] > 0.040 and abs(moved[0]) < 0.01 and abs(moved[1]) < 0.01
    assert gripper > 0.5
    assert ep.metadata.leader == "gamepad" and ep.end["verdict"] == "keep"


@pytest.mark.parametrize(("leader", "error"), [
    ("keyboard", "standard input is not a terminal: run dfmp collect in one .over SSH: ssh -t"),
    ("spacemouse", "no SpaceMouse found: plug it in"),
    ("gamepad", "no gamepad at .*/js9: plug it in"),
])
def test_a_leader_that_cannot_run_is_refused_up_front_in_one_line(tmp_path, private_bus, monkeypatch, leader, error):
    from dfmp.collect.errors import CollectError

    if leader == "spacemouse":
        pytest.importorskip("pyspacemouse")
        use_fake_hid(monkeypatch, HidRecording(tmp_path, devices=0))
    port = str(tmp_path / "js9") if leader == "gamepad" else ""  # a device path that is surely not there
    cfg = CollectConfig(robot="ur5", leader=leader, episodes=1, out=tmp_path / "out", fast=False, cameras=(), port=port)
    with pytest.raises(CollectError, match=error) as e:  # pytest's stdin is no terminal; no process was started
        run_collect(cfg)
    assert "\n" not in str(e.value) and not (tmp_path / "out").exists()
