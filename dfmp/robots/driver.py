"""The one driver interface, the driver registry, and the safe wrapper that drives any backend.

A **backend** (sim, UR5 over ur-rtde, Franka over panda-python) implements :class:`Driver`:
``command(q, gripper)`` sends ONE dense target, meant to be called at the backend's own rate
``rate_hz`` (sim 500 Hz, UR5 servoJ 500 Hz, Franka 1 kHz). Backends do no interpolation and no
checking of their own.

:class:`SafeDriver` is a :class:`Driver` too, for sparse targets (a 30 Hz stream): its
``command`` only stores the newest target (non-blocking, thread-safe); every ``step()`` runs
one cycle — safety filter → ruckig interpolator → last-line sample check → backend — and
returns a :class:`ControlCycle` that says what happened. Drive it lock-step (call ``step()``
yourself, e.g. with a :class:`~dfmp.clock.SimClock` advanced by one period per step) or live
(``start()`` runs the cycle on a thread paced by :class:`~dfmp.rate.RateLoop`):

    backend = make_driver("ur5", host="192.168.1.10")
    with SafeDriver(backend) as robot:           # connect, reset the interpolator at the measured q
        robot.start()                            # 500 Hz servo thread
        robot.command(q_target, gripper)         # from the 30 Hz teleop / policy stream
        robot.read_state()                       # newest JointState

Registry: ``@register_driver("ur5")`` on a backend class; :func:`make_driver` reads the registry. A robot
of several arms is driven by the composite backend (one backend per arm, its own host each), so
``make_driver("panda_bimanual", host={"left": ..., "right": ...})`` needs no registration of its own.
The backends live in :mod:`dfmp.robots.drivers` (imported on first use of the registry; their
hardware client libraries are imported only in ``connect()``).
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np

from dfmp.clock import NS_PER_S, Clock, WallClock
from dfmp.messages import JointState
from dfmp.rate import RateLoop, RateStats
from dfmp.registry import Registry
from dfmp.robots.errors import RobotError
from dfmp.robots.interpolator import InterpolatorOutput, JointInterpolator, gripper_max_step, slew_gripper
from dfmp.robots.safety import Command, SafetyConfig, SafetyLayer, SafetyOutput, SafetyStatus

if TYPE_CHECKING:
    from dfmp.robots.spec import RobotSpec


class DriverError(RobotError):
    """A driver could not connect, was used before connecting, or its backend failed."""


class Driver(ABC):
    """A robot (all its arms), as every part of dfmp sees it.

    Attributes:
        spec: the robot's spec (joint names, limits, ``driver_hz``).
        rate_hz: how often ``command`` is meant to be called [Hz].
        stands_in: class flag: the backend stands in for any robot and is built with ``robot=<name>``
            (the hardware-free ``kinematic`` backend); a real backend knows its robot.
    """

    spec: RobotSpec
    rate_hz: float
    stands_in: ClassVar[bool] = False

    @abstractmethod
    def connect(self) -> None:
        """Open the connection (import the client library, reach the robot). Raises DriverError."""

    @abstractmethod
    def read_state(self) -> JointState:
        """The newest measured state: positions [rad], velocities [rad/s], efforts, gripper in [0, 1]."""

    @abstractmethod
    def command(self, q: np.ndarray, gripper: np.ndarray | None = None) -> None:
        """Send joint targets (n,) [rad] and gripper targets (g,) in [0, 1]; returns without waiting."""

    @abstractmethod
    def hold(self) -> None:
        """Stop where the robot is (decelerate within its limits) and stay there."""

    @abstractmethod
    def close(self) -> None:
        """Stop and disconnect. Safe to call twice."""

    def __enter__(self) -> Driver:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------- registry

DRIVERS: Registry[type[Driver]] = Registry("driver", error=DriverError, package="dfmp.robots.drivers", skip=("gripper_worker",),
                                           plugins="dfmp.robots")
"""Backends by name; the ``dfmp.robots.drivers`` modules and the robot plugins (entry-point group
``dfmp.robots``, see :data:`dfmp.robots.spec.PLUGIN_GROUP`) register themselves on first lookup (no
hardware library is imported until a backend connects)."""
D = TypeVar("D", bound=type[Driver])


def register_driver(name: str, *aliases: str) -> Callable[[D], D]:
    """Class decorator: register a backend under ``name`` and optional ``aliases`` (e.g. the robot
    name it drives, so ``make_driver(spec.name)`` works), written once, read by :func:`make_driver`."""
    return DRIVERS.register(name, *aliases, name_attr="driver_name")  # type: ignore[return-value]


def driver_names() -> tuple[str, ...]:
    """Every registered backend name and alias."""
    return DRIVERS.names(aliases=True)


def driver_class(name: str) -> type[Driver]:
    """The backend registered as ``name``; for a registered robot of several arms with no backend of its
    own, the composite driver (one backend per arm, :mod:`dfmp.robots.drivers.composite`)."""
    if name not in DRIVERS:
        from dfmp.robots.spec import ROBOTS, get_robot_spec

        if name in ROBOTS and get_robot_spec(name).n_arms > 1:
            return DRIVERS.get("composite")
    return DRIVERS.get(name)


def make_driver(name: str, **kwargs: Any) -> Driver:
    """Build the backend for ``name`` (:func:`driver_class`) with its keyword arguments (not yet connected);
    a backend that stands in for any robot, reached by a robot's name, is built for that robot."""
    cls = driver_class(name)
    if cls.stands_in and name != cls.driver_name:
        kwargs.setdefault("robot", name)
    return cls(**kwargs)


# ---------------------------------------------------------------------- the safe wrapper


@dataclass(frozen=True, eq=False)
class ControlCycle:
    """What one :meth:`SafeDriver.step` did.

    Attributes:
        stamp_ns: when the cycle ran [ns] (the wrapper's clock).
        safety: the safety verdict (status, reason, hold).
        interp: the interpolator's sample (q, qd, qdd, new_calculation, duration_us).
        q_sent: (n,) what the backend received [rad].
        gripper_sent: (g,) gripper command sent, in [0, 1].
        duration_us: wall time of the whole cycle (safety + interpolation + backend call) [us].
    """

    stamp_ns: int
    safety: SafetyOutput
    interp: InterpolatorOutput
    q_sent: np.ndarray
    gripper_sent: np.ndarray
    duration_us: float


class SafeDriver(Driver):
    """Safety layer + ruckig interpolator in front of a backend, cycling at the backend's rate.

    Args:
        backend: the dense-target driver (not yet connected; :meth:`connect` connects it).
        safety: safety thresholds; defaults when None.
        clock: time source for command arrival and the watchdog; :class:`WallClock` when None.
            In lock-step, pass a :class:`~dfmp.clock.SimClock` and advance it one period per step.
        limit_scale: fraction of the spec's v/a/j limits the interpolator plans with.
    """

    def __init__(
        self,
        backend: Driver,
        safety: SafetyConfig | None = None,
        clock: Clock | None = None,
        limit_scale: float = 1.0,
    ) -> None:
        if not backend.rate_hz > 0:
            raise DriverError(f"backend rate_hz must be > 0, got {backend.rate_hz!r}")
        self.backend = backend
        self.spec = backend.spec
        self.rate_hz = float(backend.rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.clock: Clock = clock if clock is not None else WallClock()
        self.safety = SafetyLayer(self.spec, safety, dt_s=self.dt_s)
        self.interp = JointInterpolator(self.spec, self.dt_s, limit_scale=limit_scale)
        self._gripper_step = gripper_max_step(self.spec, self.dt_s)
        self._lock = threading.Lock()
        self._safety_lock = threading.Lock()  # e-stop calls come from bus threads, filter runs in the cycle
        self._pending: Command | None = None
        self._state: JointState | None = None
        self._q_sent: np.ndarray | None = None
        self._gripper_sent = np.zeros(self.spec.n_arms)
        self._hold_requested = False
        self._connected = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._loop: RateLoop | None = None
        self.last_cycle: ControlCycle | None = None
        self.on_cycle: Callable[[ControlCycle, JointState], None] | None = None
        self.errors: list[BaseException] = []

    # ------------------------------------------------------------------ Driver
    def connect(self) -> None:
        """Connect the backend and start holding at its measured position.

        Calling it again (e.g. after a sim task reset moved the robot) re-seats the interpolator
        and the safety layer on the new measured position; the e-stop latch is kept.
        """
        self.backend.connect()
        state = self.backend.read_state()
        self._state = state
        q = np.asarray(state.position, float)
        out = (q < self.spec.q_min - 1e-3) | (q > self.spec.q_max + 1e-3) | ~np.isfinite(q)
        if out.any():
            self.backend.close()
            idx = np.flatnonzero(out).tolist()
            raise DriverError(
                f"{self.spec.name} is outside its position limits at joint(s) {idx}: q={q[idx].tolist()}, "
                f"limits [{self.spec.q_min[idx].tolist()}, {self.spec.q_max[idx].tolist()}]; move it back by hand"
            )
        self.interp.reset(q)
        grip = np.asarray(state.gripper, float) if len(state.gripper) == self.spec.n_arms else np.zeros(self.spec.n_arms)
        grip = np.where(np.isfinite(grip), grip, 0.0)  # a NaN reading must never become the held target
        self.safety.reset(q, np.clip(grip, 0.0, 1.0))
        self._q_sent = self.interp.state[0]
        self._gripper_sent = np.clip(grip, 0.0, 1.0)
        with self._lock:  # a (re)connect forgets commands meant for the robot as it was
            self._pending = None
            self._hold_requested = False
        self._connected = True

    def read_state(self) -> JointState:
        """The backend state read at the start of the last cycle (before that cycle's target was sent)."""
        if self._state is None:
            raise DriverError("read_state before connect()")
        return self._state

    def command(self, q: np.ndarray, gripper: np.ndarray | None = None, source: str = "") -> None:
        """Store the newest sparse target (n,) [rad] + (g,) gripper; the next cycle judges it. Thread-safe."""
        cmd = Command(
            q=np.array(q, dtype=float, copy=True).reshape(-1),
            gripper=np.zeros(0) if gripper is None else np.array(gripper, dtype=float, copy=True).reshape(-1),
            arrival_ns=self.clock.now_ns(),
            source=source,
        )
        with self._lock:
            self._pending = cmd
            self._hold_requested = False

    def hold(self) -> None:
        """Decelerate and hold until the next command."""
        with self._lock:
            self._pending = None
            self._hold_requested = True

    def estop(self, reason: str = "e-stop") -> None:
        """Latch the e-stop (decelerate and hold until :meth:`clear_estop`). Thread-safe."""
        with self._safety_lock:
            self.safety.estop(reason)

    def clear_estop(self) -> None:
        """Release the e-stop; motion resumes with the next command sent after this call. Thread-safe."""
        with self._lock:
            self._pending = None
        with self._safety_lock:
            self.safety.clear_estop(self.clock.now_ns())

    def close(self) -> None:
        """Stop the cycle thread, hold the backend and close it."""
        self.stop()
        if self._connected:
            try:
                self.backend.hold()
            finally:
                self._connected = False
                self.backend.close()

    # ------------------------------------------------------------------ the cycle
    def step(self) -> ControlCycle:
        """One control cycle at the backend's rate: read, judge, interpolate, send."""
        if not self._connected or self._q_sent is None:
            raise DriverError("step before connect()")
        t0 = time.perf_counter_ns()
        now = self.clock.now_ns()
        with self._lock:
            cmd, self._pending = self._pending, None
            hold_req = self._hold_requested
        self._state = self.backend.read_state()
        with self._safety_lock:
            verdict = self.safety.filter(now, cmd)
        if verdict.hold or hold_req:
            if not self.interp.holding:
                self.interp.hold()
        elif verdict.new_target:
            self.interp.set_target(verdict.q_target, verdict.qd_target)
        sample = self.interp.update()
        q = self.safety.limit_sample(self._q_sent, sample.q, self.dt_s)
        grip = slew_gripper(self._gripper_sent, verdict.gripper, self._gripper_step)
        self.backend.command(q, grip)
        self._q_sent, self._gripper_sent = q, grip
        cycle = ControlCycle(now, verdict, sample, q, grip, (time.perf_counter_ns() - t0) / 1e3)
        self.last_cycle = cycle
        if self.on_cycle is not None:
            self.on_cycle(cycle, self._state)
        return cycle

    def start(self) -> None:
        """Run :meth:`step` on a thread at ``rate_hz`` (paced by a drift-free RateLoop on the clock)."""
        if self._thread is not None:
            return
        if not self._connected:
            raise DriverError("start before connect()")
        self._stop.clear()
        self._loop = RateLoop(self.rate_hz, self.clock)
        self._thread = threading.Thread(target=self._run, args=(self._loop,), name=f"{self.spec.name}-servo", daemon=True)
        self._thread.start()

    def _run(self, loop: RateLoop) -> None:
        try:
            while not self._stop.is_set():
                loop.sleep()
                self.step()
        except BaseException as e:  # keep the robot safe: hold, and report to whoever stops us
            self.errors.append(e)
            try:
                self.backend.hold()
            except Exception as e2:
                self.errors.append(e2)

    def stop(self) -> None:
        """Stop the cycle thread (the backend keeps its last target)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def rate_stats(self) -> RateStats | None:
        """Timing of the cycle thread (None before :meth:`start`)."""
        return self._loop.stats() if self._loop is not None else None

    def safety_counters(self) -> dict[str, int]:
        """A consistent copy of the safety layer's counters (thread-safe)."""
        with self._safety_lock:
            return dict(self.safety.counters)

    @property
    def status(self) -> SafetyStatus | None:
        """Safety status of the last cycle."""
        return self.last_cycle.safety.status if self.last_cycle is not None else None

    def __repr__(self) -> str:
        return f"SafeDriver({self.backend!r}, {self.rate_hz:g} Hz, status={self.status})"


def period_ns(rate_hz: float) -> int:
    """One cycle of ``rate_hz`` [ns]."""
    return int(round(NS_PER_S / rate_hz))
