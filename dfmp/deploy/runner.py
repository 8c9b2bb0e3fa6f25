"""The policy runner: observation window → policy → timestamped :class:`~dfmp.messages.ActionChunk`.

    buf = ObservationBuffer(T_o=2, dt_ns=33_333_333, cameras=("front",))
    buf.add_state(js.stamp_ns, state_vector(js))           # every state that arrives (any rate)
    buf.add_image("front", frame.stamp_ns, frame.to_rgb())  # every camera frame
    runner = PolicyRunner(InferencePolicy.load(run), dt_ns=33_333_333, seed=0)
    result = runner.infer(buf.window(), prefix)              # sync: -> InferenceResult(chunk, latency_s)

    worker = AsyncRunner(runner); worker.start()
    worker.submit(window, prefix)                            # live: returns at once, False if busy
    result = worker.poll()                                   # the finished chunk, or None

The window (T_o steps, ``dt_ns`` apart, ending at the newest state) is aligned by stamps: each step
takes the newest sample at or before its time (zero-order hold, as the exporter resamples), and
steps before the first sample repeat it (the training sampler's edge padding).

A chunk answers the window's newest stamp: ``stamp_ns = window.stamp_ns`` and
``start_offset = -(T_o - 1)`` (row ``T_o - 1`` of the policy's prediction is the action for the
latest observation — Diffusion Policy's timeline), so the controller executes each action at its
own time, however long the inference took.

Prefix conditioning: a policy says whether it can continue a plan (``Predictor.supports_prefix``,
from the policy class's ``SUPPORTS_PREFIX``; DFMP can, the baselines cannot). The runner turns a
:class:`~dfmp.deploy.scheduler.Prefix` (robot units) into the policy's prefix with ``Predictor.prefix``
(DFMP: normalized, tokenized, and clamped at every Euler step). Which switching mode runs is chosen
before the runner is built (:func:`dfmp.deploy.scheduler.resolve_switch`); a prefix handed to a
policy without support is not used (counted as ``prefix_unsupported``).
"""

from __future__ import annotations

import threading
import time
from bisect import bisect_right
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from dfmp.deploy.errors import DeployError, IncompatibleCheckpointError
from dfmp.deploy.scheduler import Prefix
from dfmp.errors import DfmpError
from dfmp.messages import ActionChunk, ActionSpace, JointState

if TYPE_CHECKING:
    import torch

    from dfmp.train.policies.base import PolicyShapes


class Predictor(Protocol):
    """What the runner needs of a policy (``dfmp.train.inference.InferencePolicy`` has it).

    Attributes:
        shapes: the sizes the policy was built for: ``T_o``, ``T_p``, ``T_a`` [steps], ``obs_dim`` (D_o),
            ``action_dim`` (D_a), ``cameras``, ``image_size`` (H, W) [px].
        supports_prefix: whether :meth:`prefix` and ``predict(..., prefix=...)`` continue a plan.
    """

    shapes: PolicyShapes
    supports_prefix: bool

    def predict(self, obs_window: Mapping[str, np.ndarray], generator: torch.Generator | None = None,
                **kw: Any) -> np.ndarray:
        """One window — ``state`` (T_o, D_o) float in robot units, ``images/<cam>`` (T_o, H, W, 3) uint8 —
        -> (T_p, D_a) float32 actions in robot units. ``kw``: ``steps=`` (sampler steps), ``prefix=``."""
        ...

    def prefix(self, actions: np.ndarray, known_steps: int) -> Any:
        """The ``predict(prefix=...)`` argument continuing ``actions`` (T_p, D_a) [robot units] over the
        first ``known_steps`` steps (only called when ``supports_prefix``)."""
        ...


def state_vector(js: JointState) -> np.ndarray:
    """The live robot's observation state: joint positions (n,) [rad] then grippers (g,) in [0, 1]."""
    return np.concatenate([np.asarray(js.position, np.float64), np.asarray(js.gripper, np.float64)])


def check_policy_fits(policy: Any, robot: str, action_space: ActionSpace, action_dim: int, obs_dim: int | None = None,
                      cameras: tuple[str, ...] | None = None) -> None:
    """Refuse a checkpoint that does not fit the robot: raises :class:`IncompatibleCheckpointError`
    naming every property that differs (robot, action space, action dimension, state size, cameras)."""
    space = action_space.name.lower()
    shapes = policy.shapes
    have = {
        "robot": getattr(policy, "robot", None),
        "action_space": (getattr(policy, "action_space", None) or "").lower() or None,
        "action_dim": int(shapes.action_dim),
        "obs_dim": int(shapes.obs_dim),
        "cameras": tuple(shapes.cameras),
    }
    want = {"robot": robot, "action_space": space, "action_dim": action_dim, "obs_dim": obs_dim,
            "cameras": None if cameras is None else tuple(cameras)}
    bad = [f"{k}: the checkpoint has {have[k]!r}, this robot needs {v!r}" for k, v in want.items()
           if v is not None and have[k] is not None and have[k] != v]
    if have["robot"] is None:
        bad.append(f"robot: the checkpoint does not say which robot it was trained on (this one is {robot!r})")
    if bad:
        raise IncompatibleCheckpointError("checkpoint does not fit: " + "; ".join(bad))


# --------------------------------------------------------------------------- observation window


@dataclass(frozen=True, eq=False)
class ObsWindow:
    """T_o observation steps, oldest first.

    Attributes:
        stamp_ns: stamp of the newest step [ns] (what a chunk answers).
        stamps_ns: (T_o,) the step times [ns], ``dt_ns`` apart.
        state: (T_o, D_o) float32 state in robot units.
        images: camera -> (T_o, H, W, 3) uint8.
    """

    stamp_ns: int
    stamps_ns: np.ndarray
    state: np.ndarray
    images: dict[str, np.ndarray] = field(default_factory=dict)

    def as_policy_input(self) -> dict[str, np.ndarray]:
        """The obs dict ``InferencePolicy.predict`` takes: ``state`` and ``images/<cam>``."""
        return {"state": self.state, **{f"images/{c}": v for c, v in self.images.items()}}


class _Series:
    """Stamped samples of one stream, oldest first, bounded."""

    def __init__(self, capacity: int) -> None:
        self.stamps: deque[int] = deque(maxlen=capacity)
        self.values: deque[np.ndarray] = deque(maxlen=capacity)

    def add(self, stamp_ns: int, value: np.ndarray) -> None:
        if self.stamps and stamp_ns < self.stamps[-1]:
            return  # out of order: keep the series monotonic (counted by the caller)
        self.stamps.append(int(stamp_ns))
        self.values.append(value)

    def at(self, t_ns: int) -> np.ndarray:
        i = bisect_right(self.stamps, t_ns) - 1
        return self.values[max(i, 0)]


class ObservationBuffer:
    """Recent states and frames; :meth:`window` aligns T_o steps by stamp (see the module docstring).

    Args:
        T_o: observation steps.
        dt_ns: spacing of the steps [ns] (the control period).
        cameras: cameras the policy needs (a window waits until each has a frame).
        capacity: samples kept per stream (at 500 Hz, 256 states cover half a second).
    """

    def __init__(self, T_o: int, dt_ns: int, cameras: tuple[str, ...] = (), capacity: int = 256) -> None:
        if T_o < 1 or dt_ns <= 0 or capacity < 1:
            raise DeployError(f"ObservationBuffer needs T_o >= 1, dt_ns > 0, capacity >= 1; got {T_o}, {dt_ns}, {capacity}")
        self.T_o, self.dt_ns, self.cameras = int(T_o), int(dt_ns), tuple(cameras)
        self._state = _Series(capacity)
        self._images = {c: _Series(max(8, T_o * 4)) for c in self.cameras}
        self._lock = threading.Lock()
        self.counters: Counter[str] = Counter()

    def add_state(self, stamp_ns: int, state: np.ndarray) -> None:
        """A state vector (D_o,) stamped ``stamp_ns`` [ns]; non-finite states are dropped and counted."""
        s = np.asarray(state, dtype=np.float32).reshape(-1)
        if not np.all(np.isfinite(s)):
            self.counters["state_nonfinite"] += 1
            return
        with self._lock:
            self._state.add(stamp_ns, s)

    def add_image(self, camera: str, stamp_ns: int, rgb: np.ndarray) -> None:
        """An (H, W, 3) uint8 image of ``camera`` stamped ``stamp_ns`` [ns] (unknown cameras are ignored)."""
        if camera not in self._images:
            self.counters["image_unknown_camera"] += 1
            return
        with self._lock:
            self._images[camera].add(stamp_ns, np.asarray(rgb, dtype=np.uint8))

    def clear(self) -> None:
        with self._lock:
            self._state = _Series(self._state.stamps.maxlen or 256)
            self._images = {c: _Series(s.stamps.maxlen or 8) for c, s in self._images.items()}

    @property
    def latest_stamp_ns(self) -> int | None:
        return self._state.stamps[-1] if self._state.stamps else None

    def window(self, at_ns: int | None = None) -> ObsWindow | None:
        """The window ending at ``at_ns`` (default: the newest state), or None until a state and
        every camera have at least one sample."""
        with self._lock:
            if not self._state.stamps or any(not s.stamps for s in self._images.values()):
                return None
            end = self._state.stamps[-1] if at_ns is None else int(at_ns)
            times = end - (self.T_o - 1 - np.arange(self.T_o, dtype=np.int64)) * self.dt_ns
            state = np.stack([self._state.at(int(t)) for t in times])
            images = {c: np.stack([s.at(int(t)) for t in times]) for c, s in self._images.items()}
        return ObsWindow(end, times, state, images)


# --------------------------------------------------------------------------- the runner


@dataclass(frozen=True, eq=False)
class InferenceResult:
    """One inference.

    Attributes:
        chunk: the chunk (T_p actions, answering ``window.stamp_ns``).
        latency_s: wall time of the inference [s].
        prefix_steps: actions clamped from the previous plan (0 without prefix conditioning).
    """

    chunk: ActionChunk
    latency_s: float
    prefix_steps: int = 0


def tcp_kinematics(policy: Any) -> Any:
    """The robot's :class:`~dfmp.robots.kinematics.Kinematics` when ``policy`` takes TCP positions (``ee_dim`` > 0,
    trained with ``--tcp``), else None; refuses a checkpoint whose TCP input does not fit its robot's arms."""
    ee_dim = int(getattr(policy, "ee_dim", 0) or 0)
    if not ee_dim:
        return None
    from dfmp.robots.kinematics import Kinematics
    from dfmp.robots.spec import get_robot_spec

    robot = getattr(policy, "robot", None)
    if robot is None:
        raise IncompatibleCheckpointError("the checkpoint takes TCP positions (--tcp) but does not say which robot's")
    spec = get_robot_spec(robot)
    if ee_dim != 3 * spec.n_arms:
        raise IncompatibleCheckpointError(f"the checkpoint takes {ee_dim} TCP coordinates, the {robot} has "
                                          f"{spec.n_arms} arm(s) (3 each)")
    return Kinematics(spec)


class PolicyRunner:
    """Calls a policy on observation windows and stamps its chunks (see the module docstring).

    Args:
        policy: an ``InferencePolicy`` (or anything with ``shapes`` and ``predict``).
        dt_ns: action spacing [ns], the control period.
        action_space: what the actions are (JOINT or EE), written into the chunks.
        seed: seed of the sampling noise (one generator for the whole run: same seed, same chunks).
        steps: sampler steps (None: the checkpoint's default).
    """

    def __init__(self, policy: Predictor, dt_ns: int, action_space: ActionSpace = ActionSpace.JOINT, seed: int = 0,
                 steps: int | None = None) -> None:
        if dt_ns <= 0:
            raise DeployError(f"dt_ns must be > 0, got {dt_ns}")
        self.policy = policy
        self.shapes = policy.shapes
        self.dt_ns = int(dt_ns)
        self.action_space = ActionSpace(action_space)
        self.steps = steps
        self.seed = int(seed)
        self.generator = self._generator(self.seed)
        self._seq = 0
        self.counters: Counter[str] = Counter()
        self.latencies_s: deque[float] = deque(maxlen=10_000)
        self._kinematics = tcp_kinematics(policy)

    def _policy_input(self, window: ObsWindow) -> dict[str, np.ndarray]:
        """The window as the policy takes it: with each arm's TCP position (``ee_xyz``, (T_o, 3·n_arms) [m], the
        forward kinematics of the window's joints) when the policy was trained with ``--tcp``."""
        obs = window.as_policy_input()
        if self._kinematics is not None:
            from dfmp.train.data.dataset import EE_KEY

            n = self._kinematics.spec.n_joints
            obs[EE_KEY] = np.stack([self._kinematics.fk(s[:n])[:, :3].reshape(-1) for s in window.state]).astype(np.float32)
        return obs

    def _generator(self, seed: int) -> Any:
        import torch

        device = getattr(self.policy, "device", None)
        gen = torch.Generator(device=device if device is not None else "cpu")
        gen.manual_seed(seed)
        return gen

    def reset(self, seed: int | None = None) -> None:
        """Restart the noise stream (a new episode in lock-step evaluation)."""
        self.generator = self._generator(self.seed if seed is None else int(seed))

    def start_offset(self) -> int:
        return -(int(self.shapes.T_o) - 1)

    def _token_prefix(self, prefix: Prefix) -> Any:
        if not self.policy.supports_prefix:
            self.counters["prefix_unsupported"] += 1
            return None
        return self.policy.prefix(prefix.actions, prefix.known_steps)

    def infer(self, window: ObsWindow, prefix: Prefix | None = None) -> InferenceResult:
        """Predict the chunk answering ``window``; ``prefix`` (T_p rows) continues the current plan."""
        kw: dict[str, Any] = {}
        if self.steps is not None:
            kw["steps"] = self.steps
        known = 0
        if prefix is not None and prefix.known_steps > 0:
            if prefix.actions.shape != (self.shapes.T_p, self.shapes.action_dim):
                raise DeployError(f"prefix has shape {prefix.actions.shape}, expected ({self.shapes.T_p}, {self.shapes.action_dim})")
            tok = self._token_prefix(prefix)
            if tok is not None:
                kw["prefix"] = tok
                known = prefix.known_steps
        t0 = time.perf_counter()
        try:
            actions = self.policy.predict(self._policy_input(window), self.generator, **kw)
        except DfmpError as e:
            raise DeployError(f"inference failed: {e}") from None
        latency = time.perf_counter() - t0
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.shapes.T_p, self.shapes.action_dim):
            raise DeployError(f"policy returned shape {actions.shape}, expected ({self.shapes.T_p}, {self.shapes.action_dim})")
        chunk = ActionChunk(window.stamp_ns, self.dt_ns, actions, self.action_space, self.start_offset(), self._seq)
        self._seq += 1
        self.counters["chunks"] += 1
        self.latencies_s.append(latency)
        return InferenceResult(chunk, latency, known)


class AsyncRunner:
    """Runs :meth:`PolicyRunner.infer` on a worker thread: the next chunk is computed while the
    current one executes. One job at a time; :meth:`submit` refuses while busy."""

    def __init__(self, runner: PolicyRunner) -> None:
        self.runner = runner
        self._job: tuple[ObsWindow, Prefix | None] | None = None
        self._result: InferenceResult | None = None
        self._error: BaseException | None = None
        self._cv = threading.Condition()
        self._stop = False
        self._busy = False
        self._thread: threading.Thread | None = None

    def start(self) -> AsyncRunner:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="policy-runner", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._job is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                window, prefix = self._job
                self._job = None
            try:
                res = self.runner.infer(window, prefix)
                err = None
            except BaseException as e:  # reported by poll(); the worker keeps serving
                res, err = None, e
            with self._cv:
                self._result, self._error, self._busy = res, err, False
                self._cv.notify_all()

    @property
    def busy(self) -> bool:
        return self._busy

    def submit(self, window: ObsWindow, prefix: Prefix | None = None) -> bool:
        """Queue one inference; False when one is still running."""
        with self._cv:
            if self._busy:
                return False
            self._busy = True
            self._job = (window, prefix)
            self._cv.notify_all()
        return True

    def poll(self, timeout_s: float = 0.0) -> InferenceResult | None:
        """The finished result (once), waiting up to ``timeout_s``; re-raises an inference error."""
        with self._cv:
            if self._result is None and self._error is None and timeout_s > 0:
                self._cv.wait_for(lambda: self._result is not None or self._error is not None, timeout_s)
            res, err = self._result, self._error
            self._result = self._error = None
        if err is not None:
            raise err
        return res

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def __enter__(self) -> AsyncRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
