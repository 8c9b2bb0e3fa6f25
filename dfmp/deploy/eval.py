"""Lock-step evaluation: the deploy components (runner, scheduler, controller) on a sim task, in one
process on simulated time — deterministic, as fast as the CPU allows, same seed → same result.

    res = evaluate(InferencePolicy.load(run), EvalConfig(episodes=50, seed=0))
    res.success_rate, res.ci95, res.modes, res.jerk_boundary     # also res.to_json()

Per control tick k (``now = k·dt``, dt = 1 / control_hz), inside :class:`PolicyActor` driven by
:func:`dfmp.sim.rollout.rollout` (the same physics path the scripted expert collects data on)::

    observe                          → ObservationBuffer (stamped now)
    every T_a ticks                  → runner.infer(window, prefix)     chunk stamped with the obs time
    chunk delivered after latency    → controller.on_chunk              (``latency_steps`` ticks later; 0 = at once)
    controller.step(now, state)      → joint targets for the sim robot

Inference latency is *simulated* (a fixed number of control ticks), so the figure does not depend
on the machine; with ``latency_steps > 0`` the prefix holds the actions executed meanwhile.

Jerk at chunk boundaries: third finite difference of the commanded joint targets,
``‖q[k+1] − 3q[k] + 3q[k−1] − q[k−2]‖ / dt³`` [rad/s³]: the largest over the three ticks whose
span holds a chunk switch (``jerk_boundary``), and the mean over the ticks whose span holds none
(``jerk_interior``), averaged over episodes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dfmp.clock import NS_PER_S
from dfmp.deploy.controller import FEEDFORWARD_GAP_S, Controller, ControllerConfig, ControlStatus, action_dim
from dfmp.deploy.errors import DeployError
from dfmp.deploy.runner import InferenceResult, ObservationBuffer, PolicyRunner, check_policy_fits
from dfmp.deploy.scheduler import AUTO, SchedulerConfig, SwitchMode, request_period_steps, resolve_switch
from dfmp.messages import ActionSpace, JointState
from dfmp.robots.safety import SafetyConfig


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for the default z); (0, 1) when n = 0."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise DeployError(f"successes must be in [0, {n}], got {successes}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_difference_interval(first: Sequence[bool], second: Sequence[bool],
                               z: float = 1.959964) -> tuple[float, float, float]:
    """Difference of two success rates measured on the same episodes (paired by seed) with its interval.

    Returns (p1 - p2, lower, upper), 95 % for the default z: Newcombe's score interval for paired proportions
    (method 10 of Newcombe, Stat. Med. 17:2635, 1998). With a both, b first only, c second only, d neither of n
    pairs, p1 = (a + b) / n and p2 = (a + c) / n, their Wilson intervals (l1, u1), (l2, u2) and
    φ = (ad - bc) / sqrt((a + b)(c + d)(a + c)(b + d)) (0 where a margin is empty):

        lower = δ - sqrt((p1 - l1)² - 2φ (p1 - l1)(u2 - p2) + (u2 - p2)²)
        upper = δ + sqrt((u1 - p1)² - 2φ (u1 - p1)(p2 - l2) + (p2 - l2)²)

    Episodes both policies pass or both fail narrow it: a paired comparison can separate two policies whose own
    Wilson intervals overlap.
    """
    if len(first) != len(second):
        raise DeployError(f"a paired comparison needs the same episodes: {len(first)} vs {len(second)} outcomes")
    n = len(first)
    if n == 0:
        return 0.0, -1.0, 1.0
    pairs = [(bool(x), bool(y)) for x, y in zip(first, second, strict=True)]
    a = sum(x and y for x, y in pairs)
    b = sum(x and not y for x, y in pairs)
    c = sum(y and not x for x, y in pairs)
    d = n - a - b - c
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson_interval(a + b, n, z)
    l2, u2 = wilson_interval(a + c, n, z)
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    phi = (a * d - b * c) / math.sqrt(margins) if margins else 0.0
    delta = p1 - p2
    lower = delta - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    upper = delta + math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return delta, max(-1.0, lower), min(1.0, upper)


def read_outcomes(path: str | os.PathLike[str]) -> list[tuple[int, bool]]:
    """(seed, success) per episode from a saved ``dfmp eval --json`` output (:meth:`EvalResult.to_json`).

    Raises DeployError naming the file and what is wrong with it (missing, not JSON, no ``per_episode`` rows:
    written by ``--compare`` or by a version before the rows were saved)."""
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise DeployError(f"{path}: no such file (save one with dfmp eval ... --json > {path})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DeployError(f"{path}: not a dfmp eval --json output ({e})") from None
    rows = doc.get("per_episode") if isinstance(doc, dict) else None
    if not isinstance(rows, list) or not rows:
        raise DeployError(f"{path}: has no per_episode rows; it must be the output of one dfmp eval --json "
                          f"(not --compare), by this version")
    try:
        return [(int(r["seed"]), bool(r["success"])) for r in rows]
    except (KeyError, TypeError, ValueError):
        raise DeployError(f"{path}: a per_episode row has no seed and success: {rows[0]!r:.120}") from None


def paired_against(result: EvalResult, other: Sequence[tuple[int, bool]], name: str = "the other run") -> dict[str, Any]:
    """``result``'s success minus ``other``'s (:func:`read_outcomes`), paired episode by episode, with the 95 %
    interval of :func:`paired_difference_interval`: ``{"difference", "ci95", "episodes", "only_this", "only_other"}``.

    Raises DeployError unless both ran the same episode seeds (the same ``--episodes`` and ``--seed``)."""
    mine = [(e.seed, bool(e.success)) for e in result.per_episode]
    if [s for s, _ in mine] != [s for s, _ in other]:
        raise DeployError(f"{name} ran other episodes ({len(other)} from seed {other[0][0] if other else '-'}) than this "
                          f"evaluation ({len(mine)} from seed {mine[0][0] if mine else '-'}): pass the same --episodes "
                          f"and --seed to pair them")
    first, second = [ok for _, ok in mine], [ok for _, ok in other]
    delta, lo, hi = paired_difference_interval(first, second)
    return {"difference": delta, "ci95": [round(lo, 4), round(hi, 4)], "episodes": len(mine),
            "only_this": sum(x and not y for x, y in zip(first, second, strict=True)),
            "only_other": sum(y and not x for x, y in zip(first, second, strict=True))}


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate.

    Attributes:
        task: sim task name (None: the checkpoint's ``task``).
        robot: robot name (None: the checkpoint's ``robot``).
        episodes: episodes to run, >= 1.
        seed: master seed; episode i's seed is drawn from it (distinct from collection seeds 0..N).
        latency_steps: simulated inference latency [control ticks], >= 0.
        switch: chunk switching; None (or ``"auto"``): prefix for a policy that can continue a plan (DFMP),
            else replace (:func:`~dfmp.deploy.scheduler.resolve_switch`).
        max_steps: control ticks per episode (None: the task's).
        video_dir: write ``episode_XXX.mp4`` for the first ``video_episodes`` episodes here.
        video_episodes: how many episodes to film.
        video_camera: the camera filmed.
        flow_steps: sampler steps (None: the checkpoint's).
        infer_every: control ticks between inferences (None: the checkpoint's T_a); fewer ticks give
            temporal ensembling more overlapping chunks to average. Fewer still when ``latency_steps`` would
            let the plan run out first (:func:`~dfmp.deploy.scheduler.request_period_steps`, as live).
        ensemble_decay: ACT's m for ``switch=ensemble``.
        blend_steps: ease each switch over this many control ticks
            (:class:`~dfmp.deploy.scheduler.SchedulerConfig`; 0: switch at once).
        jpeg_quality: camera frames reach the policy through a JPEG round trip at this quality, as
            ``dfmp collect`` records them and the live sim camera node sends them (0: raw renders, a
            view the policy never had in training: 2-3 grey levels off on average at 64×64).
        robot_path: drive the arm through the live robot node's safety layer and ruckig interpolator
            (:func:`dfmp.sim.rollout.sim_robot`, what ``dfmp collect --fast`` records through and a live
            ``dfmp deploy --sim`` drives, with deploy's safety settings: ``controller.FEEDFORWARD_GAP_S``) instead
            of handing each tick's target to the actuators; see :func:`dfmp.sim.rollout.rollout`.
    """

    task: str | None = None
    robot: str | None = None
    episodes: int = 50
    seed: int = 0
    latency_steps: int = 0
    switch: SwitchMode | None = None
    max_steps: int | None = None
    video_dir: Path | None = None
    video_episodes: int = 4
    video_camera: str = "front"
    flow_steps: int | None = None
    infer_every: int | None = None
    ensemble_decay: float = 0.01
    blend_steps: int = 0
    jpeg_quality: int = 90
    robot_path: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.jpeg_quality <= 100:
            raise DeployError(f"jpeg_quality must be in 0..100 (0 = raw renders), got {self.jpeg_quality}")
        if self.infer_every is not None and self.infer_every < 1:
            raise DeployError(f"infer_every must be >= 1 control ticks, got {self.infer_every}")
        if self.episodes < 1:
            raise DeployError(f"episodes must be >= 1, got {self.episodes}")
        if self.latency_steps < 0:
            raise DeployError(f"latency_steps must be >= 0 control ticks, got {self.latency_steps}")
        SchedulerConfig(blend_steps=self.blend_steps)  # refuses a bad blend before a policy is loaded
        if self.switch is not None and self.switch != AUTO:
            try:
                object.__setattr__(self, "switch", SwitchMode(self.switch))
            except ValueError:
                allowed = [AUTO, *(m.value for m in SwitchMode)]
                raise DeployError(f"unknown switch mode {self.switch!r}; allowed: {allowed}") from None
        else:
            object.__setattr__(self, "switch", None)

    def episode_seeds(self) -> list[int]:
        return [int(s) for s in np.random.default_rng([self.seed, 6]).integers(1_000_000, 2**31 - 1, self.episodes)]


@dataclass(frozen=True)
class EpisodeResult:
    """One episode: seed, success, mode, ticks, chunks, jerk means [rad/s³], hold ticks, and the furthest of the
    task's stages it reached (None: none, or a task without stages)."""

    seed: int
    success: bool
    mode: str | None
    steps: int
    chunks: int
    jerk_boundary: float
    jerk_interior: float
    holds: int
    stage: str | None = None


@dataclass(frozen=True)
class EvalResult:
    """Summary over episodes (see :meth:`to_json`)."""

    success_rate: float
    episodes: int
    ci95: tuple[float, float]
    modes: dict[str, int]
    jerk_boundary: float
    jerk_interior: float
    inference_ms_p50: float
    switch: str
    latency_steps: int
    per_episode: list[EpisodeResult] = field(default_factory=list)
    robot_path: bool = False
    stages: tuple[str, ...] = ()
    """The task's milestones in order (empty for a task without them)."""

    def failed_at(self) -> dict[str, int]:
        """Failed episodes by the furthest stage they reached (``"none"``: not even the first), in stage order."""
        if not self.stages:
            return {}
        got = Counter(e.stage or "none" for e in self.per_episode if not e.success)
        return {s: got[s] for s in ("none", *self.stages) if got[s]}

    def to_json(self) -> dict[str, Any]:
        """``{"success_rate", "episodes", "ci95", "modes", ..., "per_episode"}``; exact floats so runs can be compared,
        and one row per episode (its seed, success, mode, stage, jerk) so two evaluations on the same seeds pair up."""
        return {
            "success_rate": self.success_rate,
            "episodes": self.episodes,
            "ci95": [round(self.ci95[0], 4), round(self.ci95[1], 4)],
            "modes": dict(sorted(self.modes.items())),
            "jerk_boundary_rad_s3": self.jerk_boundary,
            "jerk_interior_rad_s3": self.jerk_interior,
            "switch": self.switch,
            "latency_steps": self.latency_steps,
            "robot_path": self.robot_path,
            "inference_ms_p50": self.inference_ms_p50,
            **({"failed_at": self.failed_at()} if self.stages else {}),
            "per_episode": [asdict(e) for e in self.per_episode],
        }


def _jerk(q: np.ndarray, boundaries: list[int], dt_s: float) -> tuple[float, float]:
    """Jerk [rad/s³] of commanded targets q (T, n): (mean over boundaries, mean over interior ticks).

    The third difference at tick k spans q[k-2 .. k+1]; a switch between ticks b-1 and b lies in the
    spans of ticks b-1, b, b+1, and the boundary's jerk is the largest of those three. Interior
    ticks are the ones whose span holds no switch.
    """
    if len(q) < 4:
        return 0.0, 0.0
    j = np.linalg.norm(q[3:] - 3 * q[2:-1] + 3 * q[1:-2] - q[:-3], axis=1) / dt_s**3  # j[i] is tick k = i + 2
    ticks = np.arange(2, len(q) - 1)
    bs = [b for b in boundaries if b > 0]
    per_b = [j[(ticks >= b - 1) & (ticks <= b + 1)].max() for b in bs if np.any((ticks >= b - 1) & (ticks <= b + 1))]
    near = np.zeros(len(ticks), dtype=bool)
    for b in bs:
        near |= (ticks >= b - 1) & (ticks <= b + 1)
    return (float(np.mean(per_b)) if per_b else 0.0), (float(j[~near].mean()) if (~near).any() else 0.0)


class PolicyActor:
    """The deploy components as a :class:`dfmp.sim.expert.Actor` for lock-step rollouts (module docstring).

    Args:
        runner: makes chunks from windows.
        controller: turns the plan into joint targets.
        spec: the robot (splits the observed state into joints and grippers).
        latency_steps: simulated inference latency [control ticks].
        control_hz: the tick rate [Hz].
        infer_every: ticks between inferences (None: T_a), at most ``request_period_steps`` of the latency.
        jpeg_quality: camera frames are JPEG-encoded at this quality and decoded (the camera path of
            collect and of a live deploy) before the policy sees them; 0 passes the raw renders.
    """

    def __init__(self, runner: PolicyRunner, controller: Controller, spec: Any, latency_steps: int = 0,
                 control_hz: float = 30.0, infer_every: int | None = None, jpeg_quality: int = 90) -> None:
        self.runner, self.controller, self.spec = runner, controller, spec
        self.latency_steps = int(latency_steps)
        self.period_ns = int(round(NS_PER_S / control_hz))
        shapes = runner.shapes
        self.T_a = int(infer_every or shapes.T_a)
        self.T_p = int(shapes.T_p)
        self.cameras = tuple(shapes.cameras)
        self.state_dim = int(shapes.obs_dim)
        self.buffer = ObservationBuffer(int(shapes.T_o), self.period_ns, self.cameras, capacity=8)
        self._frame: np.ndarray | None = None
        self._cams = {}
        if jpeg_quality > 0:
            from dfmp.robots.cameras import JpegEncoder, SimCamera

            enc = JpegEncoder(int(jpeg_quality))
            self._cams = {c: SimCamera(c, lambda: self._frame, encoder=enc) for c in self.cameras}
        self.reset(0)

    def _seen(self, cam: str, rgb: np.ndarray) -> np.ndarray:
        """The frame as the policy gets it: through the camera's encoder and the deploy decoder, or raw."""
        if cam not in self._cams:
            return rgb
        self._frame = rgb
        return self._cams[cam].grab().to_rgb()

    def reset(self, seed: int) -> None:
        self.controller.reset()
        self.buffer.clear()
        self.runner.reset(seed)
        self._k = 0
        self._pending: tuple[InferenceResult, int] | None = None
        self._next_infer = 0
        self.q_log: list[np.ndarray] = []
        self.boundaries: list[int] = []
        self.holds = 0
        self.chunks = 0

    def _state(self, now_ns: int, state: np.ndarray) -> JointState:
        n, g = self.spec.n_joints, self.spec.n_arms
        z = np.zeros(n)
        return JointState(now_ns, self.spec.joint_names, state[:n], z, z, state[n : n + g])

    def act(self, obs: dict[str, np.ndarray], t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Joint targets (n,) [rad] and grippers (g,) for tick ``k`` (``t_s`` is k / control_hz)."""
        k, now = self._k, self._k * self.period_ns
        state = np.asarray(obs["state"], dtype=np.float64)
        self.buffer.add_state(now, state[: self.state_dim])  # proprioception first: a camera run's prefix
        for cam in self.cameras:
            self.buffer.add_image(cam, now, self._seen(cam, obs[f"images/{cam}"]))
        if self._pending is not None and self._pending[1] <= now:
            self.controller.on_chunk(self._pending[0].chunk, now)
            self._pending = None
        if self._pending is None and k >= self._next_infer:
            self._infer(now)
            self._next_infer = k + request_period_steps(self.T_a, self.T_p, self.runner.start_offset(),
                                                        self.latency_steps * self.period_ns, 0, self.period_ns)
        out = self.controller.step(now, self._state(now, state))
        if out.command is not None:
            q, g = out.command.position, out.command.gripper
        else:
            n = self.spec.n_joints
            q, g = state[:n].copy(), state[n : n + self.spec.n_arms].copy()
        if out.new_chunk:
            self.boundaries.append(k)
        if out.status.holding or out.status is ControlStatus.WAITING:
            self.holds += 1
        self.q_log.append(np.asarray(q, dtype=np.float64).copy())
        self._k += 1
        return q, g

    def _infer(self, now: int) -> None:
        window = self.buffer.window()
        if window is None:
            return
        ready = now + self.latency_steps * self.period_ns
        prefix = None
        if self.controller.config.scheduler.mode is SwitchMode.PREFIX and self.controller.scheduler.newest is not None:
            first = window.stamp_ns + self.runner.start_offset() * self.period_ns
            prefix = self.controller.scheduler.prefix_for(first, self.period_ns, self.T_p, until_ns=ready)
        res = self.runner.infer(window, prefix)
        self.chunks += 1
        if self.latency_steps == 0:
            self.controller.on_chunk(res.chunk, now)
        else:
            self._pending = (res, ready)


def _space(policy: Any) -> ActionSpace:
    name = (getattr(policy, "action_space", None) or "joint").upper()
    try:
        return ActionSpace[name]
    except KeyError:
        raise DeployError(f"checkpoint action space {name.lower()!r} is not one of {[a.name.lower() for a in ActionSpace]}") from None


def policy_task(task_name: str, spec: Any, shapes: Any, extra_cameras: tuple[str, ...] = ()) -> Any:
    """The sim task a policy of ``shapes`` is evaluated on: it renders the policy's cameras (and
    ``extra_cameras``) at the policy's image size, the frames the policy sees."""
    from dfmp.sim.tasks import make_task

    return make_task(task_name, robot=spec, cameras=(*shapes.cameras, *extra_cameras), image_size=tuple(shapes.image_size))


def evaluate(policy: Any, config: EvalConfig, progress: Any = None) -> EvalResult:
    """Run ``config.episodes`` lock-step episodes of ``policy`` (an InferencePolicy) on its sim task.

    ``progress(i, n)`` is called after each episode when given.
    """
    from dfmp.deploy.features import checkpoint_features
    from dfmp.robots.spec import get_robot_spec
    from dfmp.sim.rollout import rollout

    pconf = getattr(policy, "config", {}) or {}
    robot = config.robot or getattr(policy, "robot", None) or pconf.get("robot")
    task_name = config.task or pconf.get("task")
    if not robot or not task_name:
        raise DeployError(f"the checkpoint names robot={robot!r}, task={task_name!r}; pass --robot and --task")
    spec = get_robot_spec(robot)
    space = _space(policy)
    shapes = policy.shapes
    hz = float(pconf.get("control_hz") or 30.0)
    check_policy_fits(policy, robot, space, action_dim(spec, space))
    switch = resolve_switch(config.switch, policy.supports_prefix, str(pconf.get("policy") or "this"),
                            getattr(policy, "prefix_by_default", None))
    if getattr(policy, "compiled", False):
        # compile now, before the task makes a MuJoCo (EGL) context in this process: the compiler stack
        # crashes when first imported after one, and the first episode's chunks are not the compile's
        policy.warm_up()
    cams = tuple(shapes.cameras)
    task = policy_task(task_name, spec, shapes)
    film_task = task
    if config.video_dir is not None and config.video_camera not in cams:  # film on a twin that also renders it
        film_task = policy_task(task_name, spec, shapes, (config.video_camera,))
    # a checkpoint without the object-state feature (a camera run trained without --privileged) is fed
    # proprioception only: the prefix of the task's state
    privileged = any(f.source == "object_state" for f in checkpoint_features(pconf, spec))
    want_dim = task.obs_dim if privileged else spec.n_joints + spec.n_arms
    if want_dim != shapes.obs_dim:
        raise DeployError(f"task {task_name!r} observes {want_dim} {'state' if privileged else 'proprioception'} "
                          f"values, the checkpoint wants {shapes.obs_dim}")
    ctrl = Controller(spec, ControllerConfig(hz=hz, action_space=space, chunk_timeout_s=3600.0,
                                             scheduler=SchedulerConfig(mode=switch, ensemble_decay=config.ensemble_decay,
                                                                       max_chunks=16, blend_steps=config.blend_steps)),
                      ik=task.ik)
    runner = PolicyRunner(policy, int(round(NS_PER_S / hz)), space, seed=config.seed, steps=config.flow_steps)
    actor = PolicyActor(runner, ctrl, spec, config.latency_steps, hz, config.infer_every, config.jpeg_quality)
    results: list[EpisodeResult] = []
    try:
        safety = SafetyConfig(feedforward_gap_s=FEEDFORWARD_GAP_S)  # the robot path as dfmp deploy runs it
        for i, seed in enumerate(config.episode_seeds()):
            film = config.video_dir is not None and i < config.video_episodes
            r = rollout(film_task if film else task, actor, seed, config.max_steps, hz, record=film,
                        robot_path=config.robot_path, safety=safety)
            jb, ji = _jerk(np.stack(actor.q_log), actor.boundaries, 1.0 / hz)
            results.append(EpisodeResult(seed, bool(r.success), r.mode, r.steps, actor.chunks, jb, ji, actor.holds, r.stage))
            if film and config.video_camera in r.frames:
                write_video(Path(config.video_dir) / f"episode_{i:03d}.mp4", r.frames[config.video_camera], hz)
            if progress is not None:
                progress(i + 1, config.episodes)
    finally:
        task.close()
        if film_task is not task:
            film_task.close()
    k = sum(r.success for r in results)
    modes = Counter(r.mode for r in results if r.mode is not None)
    lat = np.asarray(runner.latencies_s) * 1e3
    return EvalResult(
        success_rate=k / len(results),
        episodes=len(results),
        ci95=wilson_interval(k, len(results)),
        modes=dict(modes),
        jerk_boundary=float(np.mean([r.jerk_boundary for r in results])),
        jerk_interior=float(np.mean([r.jerk_interior for r in results])),
        inference_ms_p50=float(np.percentile(lat, 50)) if len(lat) else 0.0,
        switch=switch.value,
        latency_steps=config.latency_steps,
        per_episode=results,
        robot_path=config.robot_path,
        stages=tuple(type(task).stages),
    )


def compare_switching(policy: Any, config: EvalConfig, modes: tuple[str, ...] | None = None,
                      progress: Any = None) -> dict[str, EvalResult]:
    """The same episodes (same seeds) under each switch mode: success and boundary jerk with and
    without prefix conditioning. ``modes`` None: prefix and replace for a policy that can continue a
    plan, else replace and ensemble."""
    if modes is None:
        modes = ("prefix", "replace") if policy.supports_prefix else ("replace", "ensemble")
    return {m: evaluate(policy, dataclasses.replace(config, switch=SwitchMode(m), video_dir=None), progress) for m in modes}


def write_video(path: Path, frames: np.ndarray, fps: float) -> None:
    """Write (T, H, W, 3) uint8 RGB frames as an mp4 (OpenCV, mp4v)."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    vw = cv2.VideoWriter(os.fspath(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    try:
        for f in frames:
            vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    finally:
        vw.release()
