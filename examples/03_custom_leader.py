"""A leader of your own: register it, then drive a follower with it through the teleop bridge.

    python examples/03_custom_leader.py [--seconds 3]

A leader is anything with ``read() -> LeaderReading`` (joint positions [rad] in the follower's
convention, gripper closure in [0, 1]). ``@register_leader("sine")`` makes it ``make_leader("sine")``
for the rest of dfmp (inside ``dfmp.collect.leaders``, or in another distribution's module listed in
the ``dfmp.leaders`` entry-point group). Here it leads a hardware-free UR5 (the ``kinematic`` driver
behind the safety layer and the interpolator), lock-step on a simulated clock: the bridge refuses to
start while leader and follower are far apart, ramps, then follows.
"""

from __future__ import annotations

import argparse

import numpy as np

from dfmp.clock import NS_PER_S, SimClock
from dfmp.collect.leaders import Leader, LeaderReading, make_leader, register_leader
from dfmp.collect.teleop import TeleopBridge
from dfmp.robots.driver import SafeDriver, make_driver
from dfmp.robots.spec import get_robot_spec


@register_leader("sine")
class SineLeader(Leader):
    """Every joint swings ``amplitude_rad`` around ``q0`` at ``hz``; the gripper closes and opens with it."""

    def __init__(self, q0: np.ndarray, clock: SimClock, amplitude_rad: float = 0.3, hz: float = 0.5) -> None:
        self.q0, self.clock, self.amplitude, self.hz = np.asarray(q0, float), clock, amplitude_rad, hz
        self.n_joints, self.n_grippers = len(self.q0), 1

    def read(self) -> LeaderReading:
        t = self.clock.now_ns() / NS_PER_S
        s = np.sin(2 * np.pi * self.hz * t)
        return LeaderReading(self.clock.now_ns(), self.q0 + self.amplitude * s, np.array([0.5 + 0.5 * s]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="simulated seconds of teleoperation")
    args = ap.parse_args()

    spec = get_robot_spec("ur5")
    clock = SimClock(0)
    leader = make_leader("sine", q0=spec.q_home + 0.4, clock=clock)  # 0.4 rad away: the bridge ramps first
    bridge = TeleopBridge(joint_names=spec.joint_names)
    control_hz, errors, phases = 30.0, [], []
    with SafeDriver(make_driver("kinematic", robot="ur5", clock=clock), clock=clock) as robot, leader:
        cycles_per_tick = round(robot.rate_hz / control_hz)
        for _ in range(int(args.seconds * control_hz)):
            out = bridge.step(leader.read(), robot.read_state().position)
            phases.append(out.phase.value)
            if out.command is not None:
                robot.command(out.command.position, out.command.gripper)
            for _ in range(cycles_per_tick):  # the driver's own rate between two leader readings
                clock.advance_ns(round(NS_PER_S / robot.rate_hz))
                robot.step()
            errors.append(float(np.abs(robot.read_state().position - leader.read().q).max()))
    print(f"phases: {' -> '.join(dict.fromkeys(phases))}")
    print(f"tracking error over the last second: max {max(errors[-int(control_hz):]):.4f} rad")


if __name__ == "__main__":
    main()
