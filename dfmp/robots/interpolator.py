"""Command interpolator: ruckig online trajectory generation at the driver's own rate.

A sparse target stream (a 30 Hz teleop or policy stream) becomes a dense, jerk-limited joint
trajectory sampled every ``dt_s`` (2 ms for the sim and UR5 servoJ, 1 ms for Franka), within
the robot spec's velocity / acceleration / jerk limits. One call per cycle, ruckig's shape:

    interp = JointInterpolator(spec)            # dt_s = 1 / spec.driver_hz
    interp.reset(q_measured)                    # start at rest where the robot is
    interp.set_target(q_target)                 # whenever a new target arrives (any rate)
    out = interp.update()                       # every driver cycle -> InterpolatorOutput
    robot.servo(out.q)
    interp.hold()                               # decelerate (jerk-limited) to rest and stay there

ruckig 0.19's open-source build cannot plan through waypoint lists offline (that needs its
cloud API), so each new target replaces the last and ruckig replans from the current
kinematic state (position, velocity, acceleration) — a continuous trajectory whatever the
target stream does. Targets are clamped to the position limits before planning, and the
sampled positions are clamped again, so the output never leaves ``[q_min, q_max]``.

Velocity feed-forward: ``set_target(q, qd)`` asks to pass ``q`` *moving* at ``qd`` (the stream's
own velocity), which removes most of the lag of stopping at every sparse target (a 0.5 Hz,
0.5 rad sine streamed at 30 Hz: mean error 0.15 → 0.04 rad on the Panda, 0.15 → 0.10 rad on
the UR5 whose jerk limit is low). A target reached while moving is followed at constant
velocity for at most ``coast_s``, then the interpolator decelerates and holds; a joint whose
stopping distance at full speed would cross a position limit from ``q`` gets ``qd = 0`` (near
the limits every target is reached at rest), and coasting stops early when its stopping point
would leave the limits.

ruckig's open-source solver has numerical edge cases (its issues #90, #160: "error in step 1" for a
target a few µrad from a state that is still accelerating; a cup_stack rollout on the Panda pair hit one).
A plan that fails is replaced by a hold from the same state (the velocity interface, which solves where
the position one did not) and counted in ``failed_plans``; the next target plans again from rest. Only a
hold that fails too raises :class:`InterpolatorError`.

The gripper is not a ruckig degree of freedom: :func:`slew_gripper` moves it toward its target
at the gripper's maximum speed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, RuckigError

from dfmp.robots.errors import RobotError

if TYPE_CHECKING:
    from dfmp.robots.spec import RobotSpec

log = logging.getLogger("dfmp.robots")


class InterpolatorError(RobotError):
    """Bad interpolator input (wrong length, non-finite value) or a ruckig calculation error."""


@dataclass(frozen=True, eq=False)
class InterpolatorOutput:
    """One sample of the trajectory, ``dt_s`` after the previous one.

    Attributes:
        q: (n,) joint positions to send [rad].
        qd: (n,) joint velocities [rad/s].
        qdd: (n,) joint accelerations [rad/s^2].
        new_calculation: ruckig planned a new trajectory in this cycle (a new target or a hold).
        duration_us: ruckig's own calculation time in this cycle [us] (0 when nothing was planned).
        finished: the trajectory has reached its target (or rest, when holding).
        holding: the interpolator is decelerating to, or resting at, a hold.
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    new_calculation: bool
    duration_us: float
    finished: bool
    holding: bool


class JointInterpolator:
    """Per-cycle ruckig OTG over all joints of a robot (arms concatenated).

    Args:
        spec: the robot; limits ``v_max`` [rad/s], ``a_max`` [rad/s^2], ``j_max`` [rad/s^3],
            ``q_min``/``q_max`` [rad], each (n,).
        dt_s: cycle time [s]; ``1 / spec.driver_hz`` when None.
        limit_scale: fraction in (0, 1] of the spec's v/a/j limits to plan with (a margin the
            safety layer checks against the full limits).
        coast_s: longest time a target reached with a non-zero velocity is followed at that
            velocity before decelerating to a hold [s].
    """

    def __init__(self, spec: RobotSpec, dt_s: float | None = None, *, limit_scale: float = 1.0, coast_s: float = 0.05) -> None:
        dt = 1.0 / float(spec.driver_hz) if dt_s is None else float(dt_s)
        if not (0.0 < dt <= 0.1):
            raise InterpolatorError(f"dt_s must be in (0, 0.1] s, got {dt_s!r}")
        if not (0.0 < limit_scale <= 1.0):
            raise InterpolatorError(f"limit_scale must be in (0, 1], got {limit_scale!r}")
        if not (0.0 <= coast_s <= 1.0):
            raise InterpolatorError(f"coast_s must be in [0, 1] s, got {coast_s!r}")
        self.coast_s = float(coast_s)
        self.spec = spec
        self.dt_s = dt
        self.n = int(spec.n_joints)
        self.q_min = np.asarray(spec.q_min, dtype=float)
        self.q_max = np.asarray(spec.q_max, dtype=float)
        self.v_max = np.asarray(spec.v_max, dtype=float) * limit_scale
        self.a_max = np.asarray(spec.a_max, dtype=float) * limit_scale
        self.j_max = np.asarray(spec.j_max, dtype=float) * limit_scale
        self._otg = Ruckig(self.n, dt)
        self._inp = InputParameter(self.n)
        self._out = OutputParameter(self.n)
        self._inp.max_velocity = self.v_max.tolist()
        self._inp.max_acceleration = self.a_max.tolist()
        self._inp.max_jerk = self.j_max.tolist()
        self._holding = False
        self._moving_target = False
        self._coast_cycles = 0
        self._ready = False
        self.failed_plans = 0
        """Plans ruckig could not compute, each replaced by a hold (module docstring)."""
        self._q = np.zeros(self.n)
        self._qd = np.zeros(self.n)
        self._qdd = np.zeros(self.n)

    # ------------------------------------------------------------------ inputs

    def _vec(self, x: np.ndarray | list | tuple, what: str) -> np.ndarray:
        v = np.asarray(x, dtype=float).reshape(-1)
        if v.shape != (self.n,):
            raise InterpolatorError(f"{what} has {v.size} values, expected {self.n} for {self.spec.name}")
        if not np.all(np.isfinite(v)):
            raise InterpolatorError(f"{what} is not finite: {v.tolist()}")
        return v

    def reset(self, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        """Start from state ``q`` (n,) [rad], velocity ``qd`` (n,) [rad/s] (rest when None); hold there."""
        q = np.clip(self._vec(q, "reset q"), self.q_min, self.q_max)
        qd = np.zeros(self.n) if qd is None else self._vec(qd, "reset qd")
        self._q, self._qd, self._qdd = q, qd, np.zeros(self.n)
        self._inp.current_position = q.tolist()
        self._inp.current_velocity = qd.tolist()
        self._inp.current_acceleration = [0.0] * self.n
        self._ready = True
        self.hold()

    def _own_stop(self, v: np.ndarray) -> np.ndarray:
        """Per joint, alone: distance [rad] of a jerk-limited stop from speed ``v`` (n,): ``v/2 · (v/a + a/j)``."""
        return 0.5 * v * (v / self.a_max + self.a_max / self.j_max)

    def stopping_distance(self, qd: np.ndarray) -> np.ndarray:
        """Upper bound (n,) [rad] of each joint's travel during a hold from velocity ``qd`` (n,) [rad/s], at zero acceleration.

        A hold is time-synchronised: every joint stops when the slowest does, after at most
        ``T = max_k(|qd_k|/a_k + a_k/j_k)`` [s], its speed only decreasing: travel <= ``|qd_i| · T``.
        """
        v = np.abs(qd)
        return v * float(np.max(v / self.a_max + self.a_max / self.j_max))

    def _stop_point_inside(self, q: np.ndarray, qd: np.ndarray, slack: float = 0.0) -> np.ndarray:
        """Per joint: a hold from (q, qd) stays inside the limits (with ``slack`` [rad] to spare)."""
        stop = q + np.sign(qd) * (self.stopping_distance(qd) + slack)
        return (stop >= self.q_min) & (stop <= self.q_max)

    def _feedforward_allowed(self, target: np.ndarray) -> np.ndarray:
        """Per joint: passing ``target`` while moving keeps the way in or out of it inside the limits.

        Reaching a moving target may need to pass it and turn back, at up to ``v_max``: the
        stop from ``v_max`` must fit on both sides of the target.
        """
        d = self._own_stop(self.v_max)
        return (target - d >= self.q_min) & (target + d <= self.q_max)

    def set_target(self, q: np.ndarray, qd: np.ndarray | None = None) -> np.ndarray:
        """Plan toward ``q`` (n,) [rad], passing it at velocity ``qd`` (n,) [rad/s] (at rest when None).

        ``qd`` is clipped into ``±v_max`` and zeroed on joints that could not stop inside the limits.
        Returns the target position after clamping to the limits.
        """
        if not self._ready:
            raise InterpolatorError("set_target before reset(q): the interpolator does not know where the robot is")
        target = np.clip(self._vec(q, "target q"), self.q_min, self.q_max)
        vel = np.zeros(self.n) if qd is None else np.clip(self._vec(qd, "target qd"), -self.v_max, self.v_max)
        vel = np.where(self._feedforward_allowed(target), vel, 0.0)
        self._inp.control_interface = ControlInterface.Position
        self._inp.target_position = target.tolist()
        self._inp.target_velocity = vel.tolist()
        self._inp.target_acceleration = [0.0] * self.n
        self._holding = False
        self._moving_target = bool(np.any(vel != 0.0))
        self._coast_cycles = 0
        return target

    def hold(self) -> None:
        """Decelerate to rest within the jerk limit and stay there until the next :meth:`set_target`."""
        self._moving_target = False
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.target_velocity = [0.0] * self.n
        self._inp.target_acceleration = [0.0] * self.n
        self._holding = True

    @property
    def holding(self) -> bool:
        """True while decelerating to, or resting at, a hold."""
        return self._holding

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Last sampled (q [rad], qd [rad/s], qdd [rad/s^2]), each (n,)."""
        return self._q.copy(), self._qd.copy(), self._qdd.copy()

    # ------------------------------------------------------------------ the cycle

    def _plan(self) -> Result | str:
        try:
            return self._otg.update(self._inp, self._out)
        except RuckigError as e:  # the Python build raises where the C++ API returns an error result
            return str(e).strip().splitlines()[0]

    def update(self) -> InterpolatorOutput:
        """Advance one cycle of ``dt_s`` and return the new sample."""
        if not self._ready:
            raise InterpolatorError("update before reset(q)")
        result = self._plan()
        if result not in (Result.Working, Result.Finished) and not self._holding:
            self.failed_plans += 1  # ruckig's numerics (module docstring): brake within the limits instead
            log.warning("ruckig could not plan to the target (%s); holding until the next target", result)
            self.hold()
            result = self._plan()
        if result not in (Result.Working, Result.Finished):
            raise InterpolatorError(f"ruckig failed with {result!r} (input: {self._inp!r})")
        self._out.pass_to_input(self._inp)
        q = np.minimum(np.maximum(np.asarray(self._out.new_position), self.q_min), self.q_max)  # np.clip is slow on (n,)
        qd = np.asarray(self._out.new_velocity)
        qdd = np.asarray(self._out.new_acceleration)
        self._q, self._qd, self._qdd = q, qd, qdd
        if self._moving_target and not self._holding and result == Result.Finished:
            # reached a moving target and no newer one came: coast a little, then decelerate and hold
            self._coast_cycles += 1
            slack = np.abs(qd) * self.dt_s
            if self._coast_cycles * self.dt_s >= self.coast_s or not np.all(self._stop_point_inside(q, qd, slack)):
                self.hold()
        return InterpolatorOutput(
            q=q,
            qd=qd,
            qdd=qdd,
            new_calculation=bool(self._out.new_calculation),
            duration_us=float(self._out.calculation_duration) if self._out.new_calculation else 0.0,
            finished=result == Result.Finished,
            holding=self._holding,
        )

    def __repr__(self) -> str:
        return f"JointInterpolator({self.spec.name}, n={self.n}, dt_s={self.dt_s:g}, holding={self._holding})"


def slew_gripper(current: np.ndarray, target: np.ndarray, max_step: np.ndarray) -> np.ndarray:
    """Move gripper commands (g,) in [0, 1] toward ``target`` by at most ``max_step`` (g,) per cycle."""
    step = np.minimum(np.maximum(np.asarray(target, float) - current, -max_step), max_step)
    return np.minimum(np.maximum(current + step, 0.0), 1.0)


def gripper_max_step(spec: RobotSpec, dt_s: float) -> np.ndarray:
    """Largest gripper command change per cycle (g,) [1/cycle]: each arm's jaw speed [m/s] over its stroke [m]."""
    out = []
    for arm in spec.arms:
        g = arm.gripper
        stroke = abs(g.open_m - g.closed_m)
        out.append(np.inf if stroke <= 0 else g.max_speed / stroke * dt_s)
    return np.asarray(out, dtype=float)
