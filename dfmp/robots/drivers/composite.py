"""A robot of several arms driven as one: one backend per arm, each with its own host (LeRobot's ``bi_so_follower``).

Every arm of the spec gets the backend registered under its arm model's name (``panda`` → franka,
``ur5`` → ur5) built on a one-arm spec of that arm (joint names keep the arm's prefix, ``left/...``) and
on the arm's own host, so a bimanual Panda is two panda-python connections and adding a third arm
type needs nothing here. The composite is one :class:`~dfmp.robots.driver.Driver` for everything
above it (one :class:`~dfmp.robots.driver.SafeDriver`, whose safety layer checks the arms against each
other):

    command(q (n_total,), gripper (n_arms,))  → each arm its slice, in spec order
    read_state()                              → the arms' states concatenated under one stamp
    hold() / close()                          → every arm, even when one of them fails

**A fault of one arm holds them all.** When an arm's call raises (a UR protective or emergency stop
refusing servoJ, a Franka reflex, a lost connection), every other arm is told to hold, the composite
latches the fault (``fault`` names the arm and its error) and raises :class:`DriverError`; until
:meth:`CompositeDriver.connect` is called again, every ``command`` is refused and only holds.

    drv = make_driver("panda_bimanual", host={"left": "172.16.0.2", "right": "172.16.1.2"})
    dfmp deploy --robot panda_bimanual --host left=172.16.0.2 --host right=172.16.1.2 ...
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

from dfmp.clock import Clock, WallClock
from dfmp.messages import JointState
from dfmp.robots.driver import Driver, DriverError, make_driver, register_driver
from dfmp.robots.spec import ArmSpec, RobotSpec, get_robot_spec


def arm_key(arm: ArmSpec) -> str:
    """The name an arm goes by on the command line and in per-arm options: its prefix without the
    slash (``left``), or its model name for an unprefixed arm."""
    return arm.prefix.rstrip("/") or arm.name


def arm_spec(spec: RobotSpec, arm: ArmSpec) -> RobotSpec:
    """A one-arm spec of ``arm`` (prefixed joint names kept), named ``<robot>/<arm key>``."""
    return RobotSpec(f"{spec.name}/{arm_key(arm)}", (arm,))


def host_option(values: Iterable[str], spec: RobotSpec) -> str | dict[str, str] | None:
    """What the ``--host`` options of a CLI mean for ``spec``: one address for a one-arm robot, per-arm
    addresses (:func:`parse_hosts`) for a robot of several arms, None when none was given."""
    values = [v for v in values if v]
    if not values:
        return None
    if spec.n_arms == 1:
        if len(values) > 1 or "=" in values[0]:
            raise DriverError(f"{spec.name} has one arm: give one --host ADDRESS, got {values}")
        return values[0]
    return parse_hosts(values, spec)


def parse_per_arm(values: str | Iterable[str] | Mapping[str, str], spec: RobotSpec, option: str = "--host",
                  unique: bool = True, error: type[Exception] = DriverError) -> dict[str, str]:
    """One value per arm of ``spec`` from ``{"left": v, ...}``, ``["left=V", "right=V"]`` or ``"left=V,right=V"``.

    Every arm needs exactly one value (and, with ``unique``, no two arms share one); a bad value raises
    ``error`` naming the arms and ``option`` (the command-line option it came from). Returns them in arm order.
    """
    keys = [arm_key(a) for a in spec.arms]
    if isinstance(values, Mapping):
        got = {str(k): str(v) for k, v in values.items()}
    else:
        items = [values] if isinstance(values, str) else list(values)
        got = {}
        for item in (p.strip() for v in items for p in str(v).split(",")):
            if not item:
                continue
            arm, sep, val = item.partition("=")
            if not sep or not arm.strip() or not val.strip():
                raise error(f"{option} for {spec.name} is ARM=VALUE per arm ({', '.join(f'{k}=...' for k in keys)}), got {item!r}")
            if arm.strip() in got:
                raise error(f"arm {arm.strip()!r} has two {option} values")
            got[arm.strip()] = val.strip()
    unknown = sorted(set(got) - set(keys))
    missing = [k for k in keys if k not in got]
    if unknown or missing:
        raise error(f"{spec.name} has arms {keys}: " + "; ".join(
            ([f"unknown arm(s) {unknown}"] if unknown else []) + ([f"no {option} for {missing}"] if missing else [])))
    if unique:
        seen: dict[str, str] = {}
        for k in keys:
            if got[k] in seen:
                raise error(f"arms {seen[got[k]]!r} and {k!r} have the same {option} {got[k]!r}; each arm has its own")
            seen[got[k]] = k
    return {k: got[k] for k in keys}


def parse_hosts(values: str | Iterable[str] | Mapping[str, str], spec: RobotSpec) -> dict[str, str]:
    """Per-arm controller addresses (:func:`parse_per_arm` of ``--host``): one each, no two alike."""
    return parse_per_arm(values, spec, "--host")


@register_driver("composite")
class CompositeDriver(Driver):
    """Several arms, one backend per arm, as one driver (multi-arm robots; see the module docstring).

    Args:
        robot: the multi-arm robot's name, used when ``spec`` is None.
        host: per-arm hosts (anything :func:`parse_hosts` reads); not needed for arms given in ``arms``.
        spec: the robot spec.
        arms: ready (unconnected) backends by arm key, in place of building them (tests, mixed setups).
        arm_kwargs: extra constructor arguments of each arm's backend by arm key (e.g. a client library).
        clock: stamps the joined states; :class:`WallClock` when None.
    """

    stands_in = True  # built with robot=<name>: it drives whichever multi-arm robot it is given

    def __init__(
        self,
        robot: str = "panda_bimanual",
        host: str | Iterable[str] | Mapping[str, str] = (),
        spec: RobotSpec | None = None,
        arms: Mapping[str, Driver] | None = None,
        arm_kwargs: Mapping[str, Mapping[str, Any]] | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.spec = spec if spec is not None else get_robot_spec(robot)
        if self.spec.n_arms < 2:
            raise DriverError(f"the composite driver drives robots of several arms; {self.spec.name!r} has one "
                              f"(use its own driver: {self.spec.arms[0].name})")
        keys = [arm_key(a) for a in self.spec.arms]
        given = dict(arms or {})
        extra = dict(arm_kwargs or {})
        bad = sorted((set(given) | set(extra)) - set(keys))
        if bad:
            raise DriverError(f"{self.spec.name} has arms {keys}, not {bad}")
        need_host = [a for a in self.spec.arms if arm_key(a) not in given]
        hosts = parse_hosts(host, RobotSpec(self.spec.name, tuple(need_host))) if need_host else {}
        self.backends: dict[str, Driver] = {}
        for a in self.spec.arms:
            k = arm_key(a)
            if k in given:
                self.backends[k] = given[k]
            else:
                self.backends[k] = make_driver(a.name, host=hosts[k], spec=arm_spec(self.spec, a), **dict(extra.get(k, {})))
        for k, b in self.backends.items():
            if b.spec.n_joints != self.spec.arms[keys.index(k)].n_joints:
                raise DriverError(f"backend of arm {k!r} drives {b.spec.n_joints} joints, the arm has {self.spec.arms[keys.index(k)].n_joints}")
        self.rate_hz = float(min(b.rate_hz for b in self.backends.values()))
        self._slices = dict(zip(keys, self.spec.joint_slices(), strict=True))
        self._names = self.spec.joint_names
        self._clock = clock if clock is not None else WallClock()
        self._connected: list[str] = []
        self.fault: str | None = None
        self._faulted: str | None = None

    # ------------------------------------------------------------------ helpers
    def _each(self, what: str, call: Callable[[str, Driver], Any]) -> dict[str, Any]:
        """``call(key, backend)`` for every arm; the first arm that raises faults them all (hold, latch, raise)."""
        out = {}
        for k, b in self.backends.items():
            try:
                out[k] = call(k, b)
            except Exception as e:
                self._trip(k, f"{what} failed: {e}")
        return out

    def _trip(self, key: str, why: str) -> None:
        self.fault, self._faulted = f"arm {key!r}: {why}", key
        errors = []
        for k, b in self.backends.items():  # hold every arm, the faulted one too (best effort)
            try:
                b.hold()
            except Exception as e:
                errors.append(f"{k}: {e}")
        also = f" (holding failed on {'; '.join(errors)})" if errors else ""
        raise DriverError(f"{self.spec.name}: {self.fault}; every arm is told to hold{also}")

    # ------------------------------------------------------------------ Driver
    def connect(self) -> None:
        """Connect every arm (a failure closes the arms already connected, naming the arm); clears a fault."""
        self.close()
        for k, b in self.backends.items():
            try:
                b.connect()
            except Exception as e:
                self.close()
                raise DriverError(f"{self.spec.name}: arm {k!r} did not connect: {e}") from None
            self._connected.append(k)
        self.fault = self._faulted = None

    def read_state(self) -> JointState:
        """Every arm's state, concatenated in spec order, stamped once (when the first arm is read)."""
        stamp = self._clock.now_ns()
        states = self._each("read_state", lambda k, b: b.read_state())
        parts = [states[k] for k in self.backends]
        return JointState(
            stamp, self._names,
            np.concatenate([np.asarray(s.position, float) for s in parts]),
            np.concatenate([np.asarray(s.velocity, float) for s in parts]),
            np.concatenate([np.asarray(s.effort, float) for s in parts]),
            np.concatenate([np.asarray(s.gripper, float).reshape(-1)[:1] for s in parts]),
        )

    def command(self, q: np.ndarray, gripper: np.ndarray | None = None) -> None:
        """Each arm its slice of q (n_total,) [rad] and its gripper (n_arms,); refused while a fault is latched."""
        if self.fault is not None:
            for b in self.backends.values():
                b.hold()
            raise DriverError(f"{self.spec.name} is faulted ({self.fault}); reconnect to resume")
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (self.spec.n_joints,):
            raise DriverError(f"{self.spec.name} takes {self.spec.n_joints} joint targets, got {q.size}")
        g = None if gripper is None else np.asarray(gripper, dtype=float).reshape(-1)
        arm_index = {k: i for i, k in enumerate(self.backends)}
        self._each("command", lambda k, b: b.command(q[self._slices[k]], None if g is None or not g.size else g[arm_index[k] : arm_index[k] + 1]))

    def hold(self) -> None:
        """Every arm holds; an arm that fails to is named after the others were told (the faulted arm's
        failure was reported when it faulted)."""
        errors = []
        for k, b in self.backends.items():
            try:
                b.hold()
            except Exception as e:
                if k != self._faulted:
                    errors.append(f"{k}: {e}")
        if errors:
            raise DriverError(f"{self.spec.name}: hold failed on {'; '.join(errors)}")

    def close(self) -> None:
        """Close every connected arm (each one even when another fails). Safe to call twice."""
        errors = []
        for k in list(self._connected):
            try:
                self.backends[k].close()
            except Exception as e:
                errors.append(f"{k}: {e}")
        self._connected = []
        if errors:
            raise DriverError(f"{self.spec.name}: close failed on {'; '.join(errors)}")

    def __repr__(self) -> str:
        arms = ", ".join(f"{k}={b!r}" for k, b in self.backends.items())
        return f"CompositeDriver({self.spec.name}, {arms}, fault={self.fault!r})"
