"""Drivers behind SafeDriver, against fakes of their client libraries at the narrowest boundary.

The fakes have ur-rtde's / panda-python's class and method names and signatures, record every
call with a timestamp, and simulate the joint state by integrating the streamed targets. The
Robotiq gripper is tested against a TCP emulator of its URCap socket protocol.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from dfmp.clock import SimClock
from dfmp.robots.driver import DRIVERS, DriverError, SafeDriver, make_driver, period_ns
from dfmp.robots.drivers.franka import FrankaDriver, PandaApi
from dfmp.robots.drivers.gripper_worker import GripperWorker
from dfmp.robots.drivers.ur5 import RobotiqGripper, RtdeApi, UR5Driver
from dfmp.robots.safety import SafetyConfig, SafetyStatus
from dfmp.robots.spec import get_robot_spec

# ---------------------------------------------------------------------- fakes


class FakeArm:
    """The simulated joint state both fake ur-rtde interfaces share; q follows each servo target."""

    def __init__(self, q0: np.ndarray, clock: SimClock | None = None) -> None:
        self.q = np.array(q0, float)
        self.qd = np.zeros_like(self.q)
        self.clock = clock
        self.calls: list[tuple[int, str, tuple]] = []  # (stamp [ns]: the clock's, else perf_counter, method, args)

    def record(self, name: str, *args: object) -> None:
        self.calls.append((self.clock.now_ns() if self.clock else time.perf_counter_ns(), name, args))

    def count(self, name: str) -> int:
        return sum(c[1] == name for c in list(self.calls))

    def servo_targets(self) -> np.ndarray:
        return np.array([c[2][0] for c in self.calls if c[1] == "servoJ"])


def fake_ur_rtde(arm: FakeArm) -> RtdeApi:
    class RTDEControlInterface:
        def __init__(self, hostname: str, frequency: float = -1.0, flags: int = 0, ur_cap_port: int = 50002, rt_priority: int = 0) -> None:
            if hostname == "10.0.0.254":
                raise RuntimeError("One of the RTDE input registers are already in use!")  # no robot there
            arm.record("RTDEControlInterface", hostname, frequency)

        def servoJ(self, q: list, speed: float, acceleration: float, time: float, lookahead_time: float, gain: float) -> bool:
            arm.record("servoJ", list(q), speed, acceleration, time, lookahead_time, gain)
            q = np.asarray(q, float)
            arm.qd = (q - arm.q) / time
            arm.q = q
            return True

        def servoStop(self, a: float = 10.0) -> bool:
            arm.record("servoStop", a)
            arm.qd[:] = 0
            return True

        def stopScript(self) -> None:
            arm.record("stopScript")

        def disconnect(self) -> None:
            arm.record("disconnect_control")

    class RTDEReceiveInterface:
        def __init__(self, hostname: str, frequency: float = -1.0, variables: list | None = None) -> None:
            arm.record("RTDEReceiveInterface", hostname, frequency)

        def getActualQ(self) -> list:
            return arm.q.tolist()

        def getActualQd(self) -> list:
            return arm.qd.tolist()

        def disconnect(self) -> None:
            arm.record("disconnect_receive")

    return RtdeApi(control=RTDEControlInterface, receive=RTDEReceiveInterface)


def fake_panda_py(arm: FakeArm) -> PandaApi:
    class State:
        def __init__(self) -> None:
            self.q, self.dq, self.tau_J = arm.q.copy(), arm.qd.copy(), np.zeros(7)

    class Panda:
        def __init__(self, hostname: str) -> None:
            arm.record("Panda", hostname)

        def recover(self) -> None:
            arm.record("recover")

        def get_state(self) -> State:
            return State()

        def start_controller(self, controller: object) -> None:
            arm.record("start_controller")

        def stop_controller(self) -> None:
            arm.record("stop_controller")

    class JointPosition:
        def set_control(self, position: np.ndarray, velocity: np.ndarray) -> None:
            arm.record("set_control", np.array(position), np.array(velocity))
            arm.q = np.array(position, float)
            arm.qd = np.array(velocity, float)

    class GripperState:
        def __init__(self, width: float) -> None:
            self.width = width

    class Gripper:
        width = 0.08

        def __init__(self, hostname: str) -> None:
            arm.record("Gripper", hostname)

        def move(self, width: float, speed: float) -> bool:
            arm.record("move", width, speed)
            Gripper.width = width
            return True

        def grasp(self, width: float, speed: float, force: float, epsilon_inner: float = 0.005, epsilon_outer: float = 0.005) -> bool:
            arm.record("grasp", width, speed, force)
            Gripper.width = max(width, 0.03)  # an object 3 cm wide stops the jaws
            return True

        def read_once(self) -> GripperState:
            return GripperState(Gripper.width)

        def stop(self) -> bool:
            arm.record("gripper_stop")
            return True

    return PandaApi(panda=Panda, joint_position_controller=JointPosition, gripper=Gripper)


def run_lockstep(robot: SafeDriver, clock: SimClock, seconds: float, stream: callable | None = None, stream_hz: float = 30.0) -> list:
    """Step ``robot`` for ``seconds`` of SimClock time; ``stream(t_s)`` gives a target at ``stream_hz``."""
    dt = period_ns(robot.rate_hz)
    every = int(round(robot.rate_hz / stream_hz))
    cycles = []
    for k in range(int(round(seconds * robot.rate_hz))):
        if stream is not None and k % every == 0:
            q, g = stream(clock.now_ns() * 1e-9)
            robot.command(q, g)
        cycles.append(robot.step())
        clock.advance_ns(dt)
    return cycles


def assert_within_limits(targets: np.ndarray, spec, dt: float) -> None:
    """Every streamed target inside the position limits; consecutive ones within v_max and a_max."""
    assert np.all(np.isfinite(targets))
    assert np.all(targets >= spec.q_min) and np.all(targets <= spec.q_max)
    v = np.diff(targets, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    assert np.all(np.abs(v) <= spec.v_max * (1 + 1e-5)), np.abs(v).max(0)
    assert np.all(np.abs(a) <= spec.a_max * (1 + 1e-3) + 1e-6), np.abs(a).max(0)


# ---------------------------------------------------------------------- UR5


@pytest.fixture
def ur5() -> tuple[SafeDriver, FakeArm, SimClock]:
    spec = get_robot_spec("ur5")
    arm = FakeArm(spec.q_home)
    clock = SimClock(1_000_000_000)
    robot = SafeDriver(UR5Driver("10.0.0.2", rtde=fake_ur_rtde(arm)), SafetyConfig(watchdog_timeout_s=0.1), clock=clock)
    robot.connect()
    return robot, arm, clock


def test_ur5_streams_servoj_within_limits_and_never_forwards_nan(ur5) -> None:
    robot, arm, clock = ur5
    spec = robot.spec
    rng = np.random.default_rng(1)
    q = spec.q_home.copy()

    def stream(t_s: float) -> tuple[np.ndarray, np.ndarray]:
        nonlocal q
        q = q + rng.normal(0, 0.15, 6)
        if rng.random() < 0.2:  # now and then a NaN command
            bad = q.copy()
            bad[rng.integers(6)] = np.nan
            return bad, np.array([0.5])
        return q.copy(), np.array([1.0])

    cycles = run_lockstep(robot, clock, 1.0, stream)
    targets = arm.servo_targets()
    assert len(targets) == 500
    assert_within_limits(targets, spec, 0.002)
    statuses = {c.safety.status for c in cycles}
    assert SafetyStatus.REJECTED in statuses and SafetyStatus.OK in statuses
    assert robot.safety.counters["rejected"] > 0
    servo = [c for c in arm.calls if c[1] == "servoJ"]
    assert all(c[2][3] == 0.002 and c[2][4] == 0.1 and c[2][5] == 300.0 for c in servo)  # time, lookahead, gain
    np.testing.assert_allclose(robot.read_state().position, targets[-2])  # getActualQ, read at the start of the last cycle


def test_ur5_out_of_limit_target_is_clamped(ur5) -> None:
    robot, arm, clock = ur5
    spec = robot.spec
    goal = spec.q_home.copy()
    goal[2] = spec.q_max[2] + 0.5  # elbow beyond +pi
    cycles = run_lockstep(robot, clock, 1.5, lambda t: (goal, None))
    targets = arm.servo_targets()
    assert SafetyStatus.CLAMPED in {c.safety.status for c in cycles}
    assert targets[:, 2].max() <= spec.q_max[2]
    assert targets[-1, 2] == pytest.approx(spec.q_max[2], abs=1e-6)
    assert_within_limits(targets, spec, 0.002)


def test_ur5_watchdog_decelerates_and_holds_on_a_stale_stream(ur5) -> None:
    robot, arm, clock = ur5
    spec = robot.spec
    far = spec.q_home + 2.5 * np.array([1, 1, -1, 1, 1, 1])
    run_lockstep(robot, clock, 0.4, lambda t: (far, None))  # moving fast toward a far target
    assert np.abs(arm.qd).max() > 1.0
    cycles = run_lockstep(robot, clock, 1.0)  # the stream stops
    stale = [i for i, c in enumerate(cycles) if c.safety.status is SafetyStatus.STALE]
    assert stale and stale[0] <= 0.1 * 500 + 1  # the watchdog fires at the timeout
    assert robot.safety.counters["stale"] == 1
    targets = arm.servo_targets()
    assert_within_limits(targets, spec, 0.002)
    tail = targets[-100:]
    np.testing.assert_allclose(tail, tail[:1].repeat(100, 0), atol=1e-12)  # at rest, holding
    assert np.all(np.abs(tail[-1] - far) > 0.05)  # stopped short of the old target


def test_ur5_estop_latches(ur5) -> None:
    robot, arm, clock = ur5
    spec = robot.spec
    run_lockstep(robot, clock, 0.3, lambda t: (spec.q_home + 1.0, None))
    robot.estop("test")
    cycles = run_lockstep(robot, clock, 1.0, lambda t: (spec.q_home - 1.0, None))  # commands keep coming
    assert all(c.safety.status is SafetyStatus.ESTOP for c in cycles)
    targets = arm.servo_targets()
    assert_within_limits(targets, spec, 0.002)
    np.testing.assert_allclose(targets[-50:], targets[-1:].repeat(50, 0), atol=1e-12)
    robot.clear_estop()
    cycles = run_lockstep(robot, clock, 0.2, lambda t: (spec.q_home - 1.0, None))
    assert cycles[-1].safety.status is SafetyStatus.OK and not np.allclose(arm.servo_targets()[-1], targets[-1])


def test_ur5_live_thread_calls_servoj_once_per_period() -> None:
    """The servo thread of ``start()``, paced by its clock: one servoJ per 2 ms tick (500 Hz), each
    told ``time = 2 ms``, targets within limits, a clean stop. A SimClock paces it, so the test counts
    ticks instead of timing the machine (the achieved wall-clock rate is measured by `make bench`)."""
    spec = get_robot_spec("ur5")
    clock = SimClock(0)
    arm = FakeArm(spec.q_home, clock=clock)
    robot = SafeDriver(UR5Driver("10.0.0.2", rtde=fake_ur_rtde(arm)), clock=clock)

    def wait_servo(n: int) -> None:
        deadline = time.monotonic() + 60
        while arm.count("servoJ") < n:
            assert time.monotonic() < deadline, f"{arm.count('servoJ')} servoJ calls, waiting for {n}"
            time.sleep(0.001)

    with robot:
        robot.command(spec.q_home + 0.2, np.array([1.0]))
        robot.start()
        wait_servo(500)
        robot.command(spec.q_home - 0.2, np.array([0.0]))  # a new target while the thread runs
        wait_servo(arm.count("servoJ") + 500)
        robot.stop()
        assert not robot.errors
    servo = [c for c in arm.calls if c[1] == "servoJ"]
    assert len(servo) >= 1000
    np.testing.assert_array_equal(np.diff([c[0] for c in servo]), 2_000_000)  # one call per tick, none skipped
    assert {c[2][3] for c in servo} == {0.002}  # servoJ(time=) is the cycle
    targets = arm.servo_targets()
    assert_within_limits(targets, spec, 0.002)
    assert np.abs(targets[-1] - (spec.q_home - 0.2)).max() < np.abs(targets[0] - (spec.q_home - 0.2)).max()
    names = [c[1] for c in arm.calls]
    assert names[-3:] == ["stopScript", "disconnect_control", "disconnect_receive"] and "servoStop" in names


def test_ur5_connect_fails_fast_without_a_robot() -> None:
    spec = get_robot_spec("ur5")
    drv = UR5Driver("10.0.0.254", rtde=fake_ur_rtde(FakeArm(spec.q_home)))
    with pytest.raises(DriverError, match="cannot connect to the UR5 at 10.0.0.254"):
        drv.connect()
    with pytest.raises(DriverError, match="not connected"):
        drv.command(spec.q_home)
    with pytest.raises(DriverError, match="lookahead"):
        UR5Driver(lookahead_time_s=1.0)


# ---------------------------------------------------------------------- Robotiq socket emulator


class RobotiqEmulator:
    """A TCP server speaking the Robotiq URCap socket protocol (ASCII lines, 'ack', 'POS n')."""

    def __init__(self) -> None:
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.lines: list[str] = []
        self.pos = 0
        self._t = threading.Thread(target=self._serve, daemon=True)
        self._t.start()

    def _serve(self) -> None:
        conn, _ = self.srv.accept()
        buf = b""
        with conn:
            while True:
                data = conn.recv(1024)
                if not data:
                    return
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    text = line.decode().strip()
                    self.lines.append(text)
                    if text == "GET POS":
                        conn.sendall(f"POS {self.pos}\n".encode())
                    elif text.startswith("SET POS "):
                        self.pos = int(text.split()[2])
                        conn.sendall(b"ack\n")
                    elif text.startswith("SET "):
                        conn.sendall(b"ack\n")
                    else:
                        conn.sendall(b"?\n")

    def close(self) -> None:
        self.srv.close()


def test_gripper_worker_ends_a_ramp_at_its_end_even_after_a_call_within_the_deadband() -> None:
    """A slow gripper call (the CI failure: the last call sent 0.992 and the 1.0 after it fell inside the
    deadband, so the jaw stopped at 253 of 255): the worker still sends the end of the range."""
    sent: list[float] = []
    release = threading.Event()
    busy = threading.Event()

    def send(c: float) -> None:
        busy.set()
        release.wait(5.0)
        sent.append(c)

    worker = GripperWorker(send, deadband=0.02)
    try:
        worker.set(0.5)
        assert busy.wait(5.0)  # the worker is inside its call for 0.5
        worker.set(0.992)  # queued while it is busy
        release.set()
        deadline = time.monotonic() + 5.0
        while worker.calls < 2 and time.monotonic() < deadline:  # 0.992 sent and recorded as sent
            time.sleep(0.005)
        worker.set(1.0)  # within the deadband of 0.992, but the end of the range
        while (not sent or sent[-1] != 1.0) and time.monotonic() < deadline:
            time.sleep(0.005)
        assert sent == [0.5, 0.992, 1.0]
        worker.set(1.0)  # already there: no call
        worker.set(1.7)  # clipped to 1.0: no call
        time.sleep(0.05)
        assert sent == [0.5, 0.992, 1.0] and worker.calls == 3 and not worker.errors
    finally:
        worker.close()


def test_ur5_with_robotiq_gripper_over_its_socket(ur5) -> None:
    _, arm, _ = ur5
    emu = RobotiqEmulator()
    spec = get_robot_spec("ur5")
    clock = SimClock(1_000_000_000)
    robot = SafeDriver(UR5Driver("10.0.0.2", rtde=fake_ur_rtde(arm), robotiq=RobotiqGripper("127.0.0.1", emu.port)), clock=clock)
    try:
        robot.connect()
        assert emu.lines[:4] == ["SET ACT 1", "SET GTO 1", "SET SPE 255", "SET FOR 100"]
        run_lockstep(robot, clock, 1.0, lambda t: (spec.q_home, np.array([1.0])))  # close at the jaw speed
        deadline = time.monotonic() + 10.0  # a deadline for the worker thread, not a rate
        while emu.pos != 255 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert emu.pos == 255
        sets = [int(s.split()[2]) for s in emu.lines if s.startswith("SET POS")]
        assert sets == sorted(sets) and sets[-1] == 255  # newest target wins, never an older one after it
        time.sleep(0.05)
        assert robot.backend.read_state().gripper[0] == pytest.approx(1.0)
    finally:
        robot.close()
        emu.close()


# ---------------------------------------------------------------------- Franka


def test_franka_streams_set_control_at_1khz_within_limits_and_grasps() -> None:
    spec = get_robot_spec("panda")
    arm = FakeArm(spec.q_home)
    clock = SimClock(0)
    robot = SafeDriver(FrankaDriver("172.16.0.2", api=fake_panda_py(arm)), SafetyConfig(watchdog_timeout_s=0.1), clock=clock)
    robot.connect()
    assert robot.rate_hz == 1000.0
    goal = spec.q_home + np.array([0.5, -0.3, 0.4, 0.3, -0.5, 0.4, 1.0])
    cycles = run_lockstep(robot, clock, 1.0, lambda t: (goal if t < 0.5 else goal * np.nan, np.array([1.0])))
    sent = np.array([c[2][0] for c in arm.calls if c[1] == "set_control"])
    assert len(sent) == 1000
    assert_within_limits(sent, spec, 0.001)
    assert SafetyStatus.STALE in {c.safety.status for c in cycles}  # NaN stream -> stale -> hold
    dq = np.array([c[2][1] for c in arm.calls if c[1] == "set_control"])
    np.testing.assert_allclose(dq[1:], np.diff(sent, axis=0) / 0.001, atol=1e-9)  # velocity feed-forward
    robot.close()
    names = [c[1] for c in arm.calls]
    assert "grasp" in names and names.index("start_controller") < names.index("stop_controller")
    grasp = next(c for c in arm.calls if c[1] == "grasp")
    assert grasp[2][2] == 20.0  # force [N]


def test_hold_decelerates_to_rest_until_the_next_command() -> None:
    spec = get_robot_spec("ur5")
    clock = SimClock(0)
    robot = SafeDriver(make_driver("kinematic", robot="ur5"), clock=clock)
    robot.connect()
    far = spec.q_home + 2.0 * np.array([1, 1, -1, 1, 1, 1])
    run_lockstep(robot, clock, 0.3, lambda t: (far, None))
    assert np.abs(robot.read_state().velocity).max() > 1.0
    robot.hold()
    cycles = run_lockstep(robot, clock, 0.8)  # the stream stops too, but the hold acts at once
    assert cycles[0].interp.holding and np.abs(cycles[-1].interp.qd).max() < 1e-9
    q_rest = cycles[-1].q_sent
    assert np.all(np.abs(q_rest - far) > 0.05)
    cycles = run_lockstep(robot, clock, 0.1, lambda t: (far, None))
    assert not cycles[-1].interp.holding and np.abs(cycles[-1].q_sent - q_rest).max() > 1e-3  # moving again


def test_connect_refuses_a_robot_outside_its_limits() -> None:
    spec = get_robot_spec("panda")
    q0 = spec.q_home.copy()
    q0[3] = spec.q_max[3] + 0.1
    backend = make_driver("kinematic", robot="panda", q0=q0)
    with pytest.raises(DriverError, match=r"outside its position limits at joint\(s\) \[3\]"):
        SafeDriver(backend).connect()


# ---------------------------------------------------------------------- registry


def test_registry_builds_backends_by_name_and_lists_them_on_error() -> None:
    spec = get_robot_spec("ur5")
    drv = make_driver("ur5", host="10.0.0.2", rtde=fake_ur_rtde(FakeArm(spec.q_home)))
    assert isinstance(drv, UR5Driver) and DRIVERS["ur5"] is UR5Driver
    assert DRIVERS["panda"] is FrankaDriver  # robot names work as driver names: make_driver(spec.name)
    with pytest.raises(DriverError, match="unknown driver 'kuka'; known: composite, franka, kinematic, panda, sim, ur5"):
        make_driver("kuka")


def test_real_client_libraries_are_imported_only_on_connect() -> None:
    drv = make_driver("ur5")  # no ur-rtde here: building is fine, connecting says what to install
    with pytest.raises(DriverError, match=r"pip install 'dfmp\[ur5\]'"):
        drv.connect()
    with pytest.raises(DriverError, match=r"pip install 'dfmp\[franka\]'"):
        make_driver("franka").connect()


def test_velocity_feedforward_cuts_the_tracking_lag_of_a_30hz_stream() -> None:
    """A 0.5 Hz, 0.4 rad sine streamed at 30 Hz to a Panda: mean error with and without feed-forward."""
    spec = get_robot_spec("panda")
    errors = {}
    for gap in (0.0, 0.1):
        clock = SimClock(0)
        robot = SafeDriver(make_driver("kinematic", robot="panda"), SafetyConfig(feedforward_gap_s=gap), clock=clock)
        robot.connect()

        def ref(t_s: float) -> np.ndarray:
            return spec.q_home + 0.4 * np.sin(np.pi * t_s)

        cycles = run_lockstep(robot, clock, 3.0, lambda t: (ref(t), None))
        t = np.arange(len(cycles)) / robot.rate_hz
        sent = np.array([c.q_sent for c in cycles])
        steady = t > 1.0
        expected = spec.q_home + 0.4 * np.sin(np.pi * t[steady])[:, None]
        errors[gap] = float(np.abs(sent[steady] - expected).mean())
        assert_within_limits(sent, spec, 0.001)
    assert errors[0.1] < 0.5 * errors[0.0], errors


@pytest.mark.parametrize("robot", ["ur5", "panda"])
def test_a_stream_ramping_into_the_limits_stops_on_them_within_v_and_a(robot: str) -> None:
    spec = get_robot_spec(robot)
    clock = SimClock(0)
    drv = SafeDriver(make_driver("kinematic", robot=robot), clock=clock)
    drv.connect()
    start = spec.q_home.copy()
    cycles = run_lockstep(drv, clock, 4.0, lambda t: (start + spec.v_max * t, None))  # at full speed, then beyond
    sent = np.array([c.q_sent for c in cycles])
    assert_within_limits(sent, spec, 1.0 / drv.rate_hz)
    assert drv.safety.counters["sample_clamped"] == 0  # the interpolator itself never asked for more
    reached = np.isclose(sent[-1], spec.q_max, atol=1e-9)
    assert reached.sum() >= spec.n_joints - 1, sent[-1] - spec.q_max  # all but a joint with a very wide range


def test_ur5_protective_stop_ends_streaming_with_a_clear_error() -> None:
    """servoJ returning False (protective stop) many times in a row must stop the stream, not be ignored."""
    spec = get_robot_spec("ur5")
    arm = FakeArm(spec.q_home)
    api = fake_ur_rtde(arm)

    class StoppedControl(api.control):
        def servoJ(self, *a: object) -> bool:
            super().servoJ(*a)
            return False

    drv = UR5Driver("10.0.0.2", rtde=RtdeApi(control=StoppedControl, receive=api.receive))
    drv.connect()
    try:
        for _ in range(drv.max_failures_in_row - 1):
            drv.command(spec.q_home)
        with pytest.raises(DriverError, match="refused 25 targets in a row"):
            drv.command(spec.q_home)
    finally:
        drv.close()
