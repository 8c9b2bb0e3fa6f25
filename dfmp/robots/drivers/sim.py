"""MuJoCo sim backend: wraps a world object injected by the caller (``robots`` never imports ``sim``).

The world is :class:`dfmp.sim.world.SimWorld` (or anything with the same methods):

    world.robot                      RobotSpec of the robot in the scene (or ``world.spec``)
    world.set_targets(q, gripper)    position-actuator targets (n,) [rad], (g,) in [0, 1]
    world.step()                     one physics step (2 ms at 500 Hz)
    world.joint_state() -> JointState
    world.time_ns                    simulated time [ns]
    world.dt_s (optional)            physics step [s]; 1 / spec.driver_hz when absent

One ``command`` = set the targets, then ONE physics step: the driver rate *is* the physics rate,
so a :class:`dfmp.robots.driver.SafeDriver` stepping this backend advances the simulation by one
``dt`` per cycle, lock-step (with a SimClock) or live (paced by the wall clock).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from dfmp.clock import Clock
from dfmp.messages import JointState
from dfmp.robots.driver import Driver, DriverError, register_driver
from dfmp.robots.spec import RobotSpec

_WORLD_METHODS = ("set_targets", "step", "joint_state")


@register_driver("sim")
class SimDriver(Driver):
    """A MuJoCo world behind the driver interface.

    Args:
        world: the simulation (see the module docstring for the methods used).
        spec: the robot spec; ``world.robot`` (or ``world.spec``) when None.
        clock: when given, states are stamped with ``clock.now_ns()`` instead of the world's
            simulated time (live processes share the wall clock: pass ``WallClock()``).
    """

    def __init__(self, world: Any, spec: RobotSpec | None = None, clock: Clock | None = None) -> None:
        missing = [m for m in _WORLD_METHODS if not callable(getattr(world, m, None))]
        if missing:
            raise DriverError(f"the sim driver needs a world with {_WORLD_METHODS}; {type(world).__name__} lacks {missing}")
        self.world = world
        self.spec = spec if spec is not None else getattr(world, "robot", None) or getattr(world, "spec", None)
        if self.spec is None:
            raise DriverError("the sim driver needs a spec (pass spec=, or a world with .robot)")
        dt = getattr(world, "dt_s", None)
        self.rate_hz = float(1.0 / dt) if dt else float(self.spec.driver_hz)
        self._q_last: np.ndarray | None = None
        self._g_last = np.zeros(self.spec.n_arms)
        self._clock = clock
        self._connected = False
        self.steps = 0

    def connect(self) -> None:
        self._connected = True
        st = self.world.joint_state()
        self._q_last = np.asarray(st.position, dtype=float).copy()
        if len(st.gripper) == self.spec.n_arms:
            self._g_last = np.asarray(st.gripper, dtype=float).copy()

    def _need(self) -> None:
        if not self._connected:
            raise DriverError("the sim driver is not connected (call connect())")

    def read_state(self) -> JointState:
        self._need()
        st = self.world.joint_state()
        if self._clock is not None:
            st = dataclasses.replace(st, stamp_ns=self._clock.now_ns())
        return st

    def command(self, q: np.ndarray, gripper: np.ndarray | None = None) -> None:
        self._need()
        self._q_last = np.asarray(q, dtype=float)
        if gripper is not None and len(gripper):
            self._g_last = np.asarray(gripper, dtype=float)
        self.world.set_targets(self._q_last, self._g_last)
        self.world.step()
        self.steps += 1

    def hold(self) -> None:
        """Keep the actuators at the last target sent (a position servo holds there)."""
        if self._connected and self._q_last is not None:
            self.world.set_targets(self._q_last, self._g_last)

    def close(self) -> None:
        self._connected = False

    def __repr__(self) -> str:
        return f"SimDriver({type(self.world).__name__}, {self.rate_hz:g} Hz)"
