"""The leader interface (what a human — or a script playing one — moves) and its registry.

A leader is a plain component: ``read()`` returns the latest :class:`LeaderReading`; it does no
bus I/O. A node publishes readings; the teleop bridge turns them into joint commands.

Register an implementation once with ``@register_leader("name")``; :func:`make_leader` reads the
registry, so there is no hand-written factory listing names.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np

from dfmp.collect.errors import LeaderError
from dfmp.registry import Registry


@dataclass(frozen=True, eq=False)
class LeaderReading:
    """One reading of a leader.

    Attributes:
        stamp_ns: capture time [ns] from the leader's clock.
        q: (n,) joint positions [rad] in the follower's joint convention.
        gripper: (g,) gripper closure in [0, 1] (0 open, 1 closed); g = number of arms.

    Every value must be finite: a NaN or Inf raises :class:`LeaderError` (naming the entries), so
    one bad sample can never reach a command.
    """

    stamp_ns: int
    q: np.ndarray
    gripper: np.ndarray

    def __post_init__(self) -> None:
        q = np.asarray(self.q, dtype=np.float64)
        g = np.asarray(self.gripper, dtype=np.float64)
        if q.ndim != 1 or g.ndim != 1:
            raise LeaderError(f"LeaderReading q and gripper must be 1-D, got shapes {q.shape} and {g.shape}")
        bad = [f"q[{i}]={q[i]}" for i in np.flatnonzero(~np.isfinite(q))] + [f"gripper[{i}]={g[i]}" for i in np.flatnonzero(~np.isfinite(g))]
        if bad:
            raise LeaderError(f"LeaderReading must be finite; non-finite entries: {', '.join(bad)}")
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "gripper", g)


class Leader(ABC):
    """A device (or script) whose joint positions the follower should copy.

    Subclasses set ``n_joints`` and ``n_grippers`` before ``read`` is first called.
    Use as a context manager to connect and close.
    """

    n_joints: int
    n_grippers: int
    lockstep: ClassVar[bool] = False
    """It can drive a lock-step (``--fast``) sim collection in one process (a script, not a person)."""
    needs_port: ClassVar[bool] = False
    """It is a device on a serial port (``--port``)."""
    needs_sim: ClassVar[bool] = False
    """It plays a sim task's expert, so it follows only the sim robot (``--sim``)."""
    streams_between_episodes: ClassVar[bool] = True
    """Its readings stream before the first :meth:`start_episode` (a device); False: only after (a script)."""
    starts_from_follower: ClassVar[bool] = False
    """It has no joints of its own (an end-effector device): each episode starts from the follower's joints
    and gripper, handed to :meth:`align` by the leader node right before :meth:`start_episode`."""
    terminal_keys: ClassVar[bool] = False
    """It is driven by keys typed in collect's terminal: collect's one reader of the terminal hands it every
    key that is not an episode key (:meth:`feed_keys`); collect refuses to start it without a terminal."""

    @classmethod
    def options(cls, robot: str, task: str, port: str) -> dict[str, Any]:
        """Constructor keyword arguments for a live collection of ``task`` on ``robot`` (``port`` when a device)."""
        return {}

    @classmethod
    def calibration_json(cls, robot: str) -> str:
        """The calibration readings for ``robot`` depend on, as JSON for the episode metadata ("" when none)."""
        return ""

    @classmethod
    def usage(cls, options: dict[str, Any]) -> str:
        """What the operator does with it (its keys, speeds), printed once when a live collect starts ("" none)."""
        return ""

    @classmethod
    def preflight(cls, options: dict[str, Any]) -> None:
        """Fail fast in collect's own process, before any node starts, with a one-line :class:`LeaderError`
        when the device cannot be used (library, device or permission missing); the default checks nothing."""
        return None

    def align(self, q: np.ndarray, gripper: np.ndarray) -> None:
        """Start from the follower's joints ``q`` (n,) [rad] and ``gripper`` (g,) in [0, 1]; only called when
        :attr:`starts_from_follower` (the default does nothing)."""
        return None

    def feed_keys(self, keys: str) -> int:
        """Keys typed in collect's terminal (only when :attr:`terminal_keys`); returns how many it bound."""
        raise LeaderError(f"the {type(self).__name__} leader takes no keys")

    def start_episode(self, seed: int) -> dict[str, Any]:
        """A new episode with ``seed`` begins; returns its plan (``duration_s`` [s], ``mode``) when it knows one."""
        return {}

    def connect(self) -> None:
        """Open the device; the default does nothing."""
        return None

    @abstractmethod
    def read(self) -> LeaderReading:
        """The latest reading: q (n_joints,) [rad], gripper (n_grippers,) in [0, 1]."""

    def close(self) -> None:
        """Release the device; the default does nothing."""
        return None

    def __enter__(self) -> Leader:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


LEADERS: Registry[type[Leader]] = Registry("leader", error=LeaderError, package="dfmp.collect.leaders",
                                           skip=("base", "dxl_emulator", "gello_config"), plugins="dfmp.leaders")
"""Leader classes by name (``gello``, ``scripted``), discovered on first read, with those of the modules
listed in the ``dfmp.leaders`` entry-point group (leaders from other distributions)."""
L = TypeVar("L", bound=type[Leader])


def register_leader(name: str) -> Callable[[L], L]:
    """Class decorator that registers a :class:`Leader` under ``name`` (written once, on the class)."""
    return LEADERS.register(name, name_attr="registry_name")  # type: ignore[return-value]


def make_leader(name: str, **kwargs: Any) -> Leader:
    """Build the leader registered as ``name`` with its constructor's keyword arguments."""
    return LEADERS.get(name)(**kwargs)
