"""``dfmp demo`` / ``make demo``: collect → train → evaluate → report, on the sim UR5, on a CPU.

1. collect ``episodes`` scripted ``pick_place`` episodes lock-step (``dfmp collect --fast``, run as a
   subprocess: ``deploy`` does not import ``collect``), state only, into ``OUT/data``;
2. train a small state-based DFMP (preset ``cpu_small``) on the CPU into ``OUT/run``;
3. evaluate ``eval_episodes`` lock-step episodes (``dfmp.deploy.eval``);
4. re-run the first ``compare_episodes`` with ``replace`` switching: success and chunk-boundary jerk
   with and without prefix conditioning, on the same seeds;
5. measure the 30 Hz control loop while chunks are inferred on a worker thread (jitter, overruns);
6. write ``OUT/report.json`` and return it.

An existing dataset with enough episodes, or a finished run with the requested steps, is reused,
so a second ``make demo`` only evaluates.

``dfmp demo --vision`` / ``make demo-vision`` (:func:`vision_config`) is the visuomotor variant: it
collects with the front and wrist cameras at the ``vision_cpu`` preset's image size, trains that
preset (a small CNN per camera, cameras + proprioception only: no object state) on the CPU,
evaluates lock-step, then runs the live hook (:func:`live_deploy`) instead of steps 4 and 5, and
writes ``runs/demo-vision/report.json``. Live figures come only from a live ``dfmp deploy --sim
--episodes`` run; where that cannot run they are ``null`` with the reason in ``live.status``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dfmp.deploy.errors import DeployError
from dfmp.messages import ACTION_SPACE_NAMES
from dfmp.train.policies.dfmp.defaults import DEFAULTS as DFMP_DEFAULTS
from dfmp.train.presets import PRESETS

DEMO_TASK = "pick_place"
DEMO_ROBOT = "ur5"  # the defaults; `dfmp demo --robot panda_bimanual --task cup_stack` is the state demo on two arms


@dataclass(frozen=True)
class DemoConfig:
    """Demo settings: output folder, episodes to collect / evaluate, training preset, steps and DFMP loss
    (cross-entropy reached a lower validation action error than the generalised KL in 3000 steps here), label
    smoothing over neighbouring bins (``label_sigma`` [bins]: 1.0 took the grasp-point error on 30 unseen
    episodes from 13.0 to 7.9 mm and success from 62 % to 76 % on the same 50 episodes; 2.0 gave 70 %), sampling
    temperature (1: the learned posterior; with the local-mean decode, ``decode_window`` [bins, "auto" = V // 8]),
    chunks drawn per inference and how many of them are averaged (``samples`` / ``consensus`` of the DFMP config;
    the demo draws one chunk, DFMP's own default, since 2026-12-23: on the demo's 3000-step checkpoint of that day
    and its 50 episodes one chunk at T 1 with the window 86 % with both grasp modes (18 / 27) at 22 ms per chunk,
    16 chunks averaging 8 (the demo's setting before) 94 % (17 / 31) at 145 ms, with a third of one chunk's
    interior jerk (1407 vs 4839 rad/s³); one chunk with the whole-vocabulary mean 84 %, with ±16 bins 78 %),
    Euler steps of the sampler (``flow_steps``), seed, CPU threads for training (1: on a shared 2-core machine a
    second thread mostly waits), seconds of loop timing, and how many of the evaluated episodes are re-run with ``replace``
    switching to compare; ``source``: DFMP's source distribution (``mask``: with confidence-ordered unmasking,
    the best single-chunk setting of the paper bench's ablation at temperature 1); ``min_p`` and ``decode_smooth`` [chunk steps]: DFMP's defaults (min-p sampling, the decoded chunk's low-pass in time). Sampling settings are applied to the loaded run, so they also hold for a reused one.
    ``vision``: the camera variant (build it with :func:`vision_config`); ``live_episodes``: episodes of
    its live ``dfmp deploy --sim`` run; ``robot`` / ``task``: the sim robot and task (a two-arm task needs a
    two-arm robot); ``action_space``: ``joint`` or ``ee`` (end-effector actions per arm, deployed through IK)."""

    out: Path = Path("runs/demo")
    robot: str = DEMO_ROBOT
    task: str = DEMO_TASK
    episodes: int = 100
    eval_episodes: int = 50
    preset: str = "cpu_small"
    steps: int = 3000
    loss: str = "ce"
    label_sigma: float = 1.0
    source: str = "mask"
    temperature: float = 1.0
    decode_window: int | str = "auto"
    min_p: float = DFMP_DEFAULTS["min_p"]
    decode_smooth: float = DFMP_DEFAULTS["decode_smooth"]
    samples: int = 1
    consensus: int = 0
    flow_steps: int = 10
    seed: int = 0
    threads: int = 1
    loop_seconds: float = 5.0
    compare_episodes: int = 20
    vision: bool = False
    live_episodes: int = 10
    action_space: str = "joint"

    def __post_init__(self) -> None:
        if self.action_space not in ACTION_SPACE_NAMES:
            raise DeployError(f"the demo's action space must be joint or ee, got {self.action_space!r}")
        if self.episodes < 2 or self.eval_episodes < 1 or self.steps < 1:
            raise DeployError(f"demo needs episodes >= 2, eval_episodes >= 1, steps >= 1; got {self.episodes}, "
                              f"{self.eval_episodes}, {self.steps}")


VISION_PRESET = "vision_cpu"


def vision_config(**kw: Any) -> DemoConfig:
    """The camera demo's settings: ``vision_cpu`` preset, one CPU thread (a quiet 2-core machine: 271 ms per
    step with one, 212 ms with two; a loaded one ran two threads 10x slower than one, each step waiting for
    the thread that was preempted), the preset's training steps (lock-step on 50 episodes: 5000 steps 92 %, 3000
    76-82 %, 1600 10-20 %), 8 chunks per inference averaging 4, over 6 Euler steps (on one 5000-step checkpoint,
    the same 50 lock-step episodes: 16/8 over 10 steps 92 %, 16/8 over 5 88 %, 8/4 over 10 90 %, 8/4 over 6 90 %,
    at 2.3-2.8x less compute than 16/8 over 10: the live policy then leaves the sim node the CPU it needs to keep
    real time), no replace comparison, out ``runs/demo-vision``; ``kw`` overrides any field."""
    base = {"out": Path("runs/demo-vision"), "preset": VISION_PRESET, "steps": PRESETS[VISION_PRESET].steps, "threads": 1,
            "compare_episodes": 0, "vision": True, "samples": 8, "consensus": 4, "flow_steps": 6,
            "source": "uniform", "temperature": 0.3, "decode_window": 0, "min_p": 0.0,
            "decode_smooth": 0.0}  # as its figures were measured
    return DemoConfig(**{**base, **kw})


def _say(msg: str) -> None:
    print(f"[demo] {msg}", file=sys.stderr, flush=True)


def _episodes_in(dataset: Path) -> tuple[int, str | None]:
    """(episodes, action space) of the demo's dataset; (0, None) before it exists."""
    ends = dataset / "meta" / "episode_ends"
    if not ends.exists():
        return 0, None
    import zarr

    root = zarr.open(str(dataset), mode="r")
    return int(root["meta/episode_ends"].shape[0]), root.attrs.get("action_space", "joint")


def collect(cfg: DemoConfig) -> Path:
    """Scripted episodes via ``dfmp collect --fast`` (subprocess); returns the zarr dataset."""
    data = Path(cfg.out) / "data"
    dataset = data / "dataset.zarr"
    have, space = _episodes_in(dataset)
    if have and space != cfg.action_space:
        raise DeployError(f"{dataset} holds {space} actions, the demo asks for {cfg.action_space}: pass another --out "
                          f"(or remove {Path(cfg.out) / 'data'})")
    if have >= cfg.episodes:
        _say(f"reusing {dataset} ({have} episodes)")
        return dataset
    if cfg.vision:
        from dfmp.train.presets import get_preset

        p = get_preset(cfg.preset)
        cams = ["--cameras", ",".join(p.cameras), "--image-size", "x".join(map(str, p.image_size))]
    else:
        cams = ["--cameras", "none"]
    cmd = [sys.executable, "-m", "dfmp", "collect", "--robot", cfg.robot, "--sim", "--task", cfg.task,
           "--leader", "scripted", "--episodes", str(cfg.episodes - have), "--out", str(data), "--fast",
           *cams, "--seed", str(cfg.seed + have), "--action-space", cfg.action_space, *(["--resume"] if have else [])]
    _say(" ".join(cmd[2:]))
    r = subprocess.run(cmd, env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    if r.returncode != 0:
        raise DeployError(f"`dfmp collect` failed with exit code {r.returncode}")
    return dataset


def sampling(cfg: DemoConfig) -> dict[str, Any]:
    """The demo's DFMP sampling settings (inference-only keys, applied to a loaded run)."""
    return {"temperature": cfg.temperature, "decode_window": cfg.decode_window, "min_p": cfg.min_p,
            "decode_smooth": cfg.decode_smooth, "samples": cfg.samples, "consensus": cfg.consensus, "flow_steps": cfg.flow_steps}


TRAIN_WALL_FILE = "train_wall.json"
"""In the run folder: ``{"train_wall_s": s}``, the training wall time summed over every (resumed) part."""


def train_policy(cfg: DemoConfig, dataset: Path) -> tuple[Path, float]:
    """Train, resume or reuse the demo DFMP; returns (run folder, training wall time [s], all parts of a
    resumed run together, from ``run/train_wall.json``)."""
    import torch

    from dfmp.train.trainer import TrainConfig, train

    run = Path(cfg.out) / "run"
    cfg_file = run / "config.json"
    saved = json.loads(cfg_file.read_text()) if cfg_file.exists() else None
    if saved is not None:
        pc = saved.get("policy_config", {})
        want = {"loss": cfg.loss, "label_sigma": cfg.label_sigma, "source": cfg.source}
        # runs from before label_sigma / source: 0 / uniform
        have = {"loss": pc.get("loss"), "label_sigma": pc.get("label_sigma", 0.0), "source": pc.get("source", "uniform")}
        if have != want:
            raise DeployError(f"{run} was trained with {have}, the demo trains with {want}: remove {run} "
                              f"(or pass another --out) to train it again")
    wall_file = run / TRAIN_WALL_FILE
    before = float(json.loads(wall_file.read_text())["train_wall_s"]) if wall_file.exists() else 0.0
    if saved is not None and saved.get("step") == cfg.steps:
        prev = Path(cfg.out) / "report.json"
        if not wall_file.exists() and prev.exists():  # runs from before train_wall.json
            before = float(json.loads(prev.read_text()).get("train_wall_s", 0.0))
        _say(f"reusing {run} (trained {cfg.steps} steps)")
        return run, before
    torch.set_num_threads(cfg.threads)
    _say(f"training DFMP ({cfg.preset}, {cfg.steps} steps) on {dataset}")
    t0 = time.perf_counter()
    train(TrainConfig(dataset=str(dataset), out=str(run), policy="dfmp", preset=cfg.preset, steps=cfg.steps,
                      device="cpu", seed=cfg.seed, val_fraction=0.05, resume=saved is not None,
                      policy_overrides={"loss": cfg.loss, "label_sigma": cfg.label_sigma, "source": cfg.source,
                                        **sampling(cfg)},
                      progress=sys.stderr.isatty()))
    total = before + time.perf_counter() - t0
    wall_file.write_text(json.dumps({"train_wall_s": round(total, 1)}))
    return run, total


def measure_loop(policy: Any, seconds: float, hz: float = 30.0, robot: str = DEMO_ROBOT) -> dict[str, float]:
    """The 30 Hz controller loop on the wall clock while chunks are inferred on a worker thread
    (the deploy loop without the bus): jitter p50/p99 [ms], overruns, inference p50 [ms]."""
    from dfmp.clock import NS_PER_S, WallClock
    from dfmp.deploy.controller import Controller, ControllerConfig
    from dfmp.deploy.runner import AsyncRunner, ObservationBuffer, PolicyRunner
    from dfmp.messages import JointState
    from dfmp.rate import RateLoop
    from dfmp.robots.spec import get_robot_spec

    spec = get_robot_spec(robot)
    dt_ns = int(round(NS_PER_S / hz))
    clock = WallClock()
    ctrl = Controller(spec, ControllerConfig(hz=hz, chunk_timeout_s=5.0))
    runner = PolicyRunner(policy, dt_ns)
    shapes = policy.shapes
    buf = ObservationBuffer(int(shapes.T_o), dt_ns)
    state = policy.neutral_state()
    loop = RateLoop(hz, clock)
    n = spec.n_joints
    with AsyncRunner(runner) as worker:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            rep = loop.sleep()
            now = clock.now_ns()
            buf.add_state(now, state)
            if (res := worker.poll()) is not None:
                ctrl.on_chunk(res.chunk, clock.now_ns())
            if not worker.busy and (w := buf.window()) is not None:
                worker.submit(w)
            ctrl.step(now, JointState(now, spec.joint_names, state[:n], np.zeros(n), np.zeros(n), state[n : n + spec.n_arms]), rep)
    s = loop.stats()
    lat = np.asarray(runner.latencies_s) * 1e3
    return {"jitter_p50_ms": s.jitter_p50_ms, "jitter_p99_ms": s.jitter_p99_ms, "overruns": s.overruns,
            "cycles": s.cycles, "inference_ms_p50": float(np.median(lat)) if len(lat) else 0.0}


def compare_replace(policy: Any, prefix_result: Any, cfg: DemoConfig) -> dict[str, Any]:
    """Re-run the first ``compare_episodes`` evaluated episodes with ``replace`` switching (no prefix):
    success and chunk-boundary jerk [rad/s³] with and without prefix conditioning, on the same seeds."""
    from dfmp.deploy.eval import EvalConfig, evaluate

    n = min(cfg.compare_episodes, len(prefix_result.per_episode))
    if n < 1:
        return {}
    rep = evaluate(policy, EvalConfig(task=cfg.task, robot=cfg.robot, episodes=n, seed=cfg.seed, switch="replace"))
    pre = prefix_result.per_episode[:n]
    if [e.seed for e in pre] != [e.seed for e in rep.per_episode]:
        raise DeployError("the comparison episodes do not share seeds with the evaluation")

    def summary(eps: list) -> dict[str, float]:
        return {"success_rate": sum(e.success for e in eps) / len(eps),
                "jerk_boundary_rad_s3": float(np.mean([e.jerk_boundary for e in eps])),
                "jerk_interior_rad_s3": float(np.mean([e.jerk_interior for e in eps]))}

    return {"episodes": n, "prefix": summary(pre), "replace": summary(rep.per_episode)}


LIVE_KEYS = ("live_success_rate", "obs_to_command_ms_p50", "loop_jitter_p99_ms", "sim_realtime_factor")
"""Report fields that only a live ``dfmp deploy --sim --episodes`` run may fill."""


def live_deploy(cfg: DemoConfig, run: Path) -> dict[str, Any]:
    """THE LIVE HOOK: ``dfmp deploy --robot ur5 --sim --task pick_place --checkpoint RUN --episodes N --json``
    through the real process graph (issue 14 item 4), as a subprocess. Returns ``{"status", **LIVE_KEYS}``:
    the figures it printed, or ``None`` for each with the reason in ``status`` when this ``dfmp deploy``
    has no live-episodes mode or the run fails. Nothing is estimated in its place."""
    none = dict.fromkeys(LIVE_KEYS)
    base = [sys.executable, "-m", "dfmp", "deploy"]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    helptext = subprocess.run([*base, "--help"], capture_output=True, text=True, env=env).stdout
    if "--episodes" not in helptext:
        return {"status": "not run: this `dfmp deploy` has no --episodes (live sim episodes, issue 14 item 4)", **none}
    sets = [arg for k, v in sampling(cfg).items() for arg in ("--set", f"{k}={json.dumps(v)}")]  # as eval ran it
    cmd = [*base, "--robot", cfg.robot, "--sim", "--task", cfg.task, "--checkpoint", str(run),
           "--episodes", str(cfg.live_episodes), "--json", *sets]
    _say(" ".join(cmd[2:]))
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    lines = [ln for ln in r.stdout.splitlines() if ln.strip().startswith("{")]
    if r.returncode != 0 or not lines:
        tail = (r.stderr.strip().splitlines() or ["no output"])[-1]
        return {"status": f"failed: `dfmp deploy` exit {r.returncode}: {tail}", **none}
    got = json.loads(lines[-1])
    if "error" in got:
        return {"status": f"failed: {got['error']}", **none, "deploy": got}
    live = {k: got.get(k) for k in LIVE_KEYS}
    if live["loop_jitter_p99_ms"] is None:  # the controller's rate stats: {"jitter_p99_ms", ...}
        live["loop_jitter_p99_ms"] = (got.get("rate") or {}).get("jitter_p99_ms")
    return {"status": "ran", "episodes": cfg.live_episodes, **live, "deploy": got}


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """The whole demo (module docstring); returns the report that is also written to ``OUT/report.json``."""
    import torch

    from dfmp.deploy.eval import EvalConfig, evaluate
    from dfmp.train.inference import InferencePolicy

    t_start = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    dataset = collect(cfg)
    collect_s = time.perf_counter() - t0
    run, train_s = train_policy(cfg, dataset)
    torch.set_num_threads(1)  # batch-1 inference: one thread is fastest on a shared CPU
    policy = InferencePolicy.load(run, device="cpu")
    policy.set_sampling(sampling(cfg))
    _say(f"evaluating {cfg.eval_episodes} episodes")
    t0 = time.perf_counter()
    res = evaluate(policy, EvalConfig(task=cfg.task, robot=cfg.robot, episodes=cfg.eval_episodes, seed=cfg.seed))
    eval_s = time.perf_counter() - t0
    if cfg.vision:
        return _vision_report(cfg, res, run, dataset, train_s, collect_s, eval_s, t_start)
    switching = compare_replace(policy, res, cfg)
    _say(f"measuring the 30 Hz loop for {cfg.loop_seconds:g} s with inference on a worker thread")
    loop = measure_loop(policy, cfg.loop_seconds, robot=cfg.robot)
    report = {
        **res.to_json(),
        "inference_ms_p50": loop["inference_ms_p50"] or res.inference_ms_p50,
        "eval_inference_ms_p50": res.inference_ms_p50,
        "train_wall_s": round(train_s, 1),
        "train_steps": cfg.steps,
        "preset": cfg.preset,
        "dfmp": {"loss": cfg.loss, "label_sigma": cfg.label_sigma, "source": cfg.source, **sampling(cfg)},
        "collect_wall_s": round(collect_s, 1),
        "eval_wall_s": round(eval_s, 1),
        "total_wall_s": round(time.perf_counter() - t_start, 1),
        "loop_jitter_p50_ms": loop["jitter_p50_ms"],
        "loop_jitter_p99_ms": loop["jitter_p99_ms"],
        "loop_overruns": loop["overruns"],
        "loop_cycles": loop["cycles"],
        "switching": switching,
        "dataset": str(dataset),
        "run": str(run),
        "task": cfg.task,
        "robot": cfg.robot,
    }
    (out / "report.json").write_text(json.dumps(report, indent=1))
    lo, hi = res.ci95
    _say(f"success {res.success_rate:.0%} of {res.episodes} (95% CI {lo:.0%}–{hi:.0%}); inference p50 "
         f"{report['inference_ms_p50']:.1f} ms; loop jitter p99 {loop['jitter_p99_ms']:.2f} ms, {loop['overruns']} overruns; "
         f"train {train_s:.0f} s; total {report['total_wall_s']:.0f} s")
    _say(f"files: dataset {dataset}, checkpoint {run}, report {out / 'report.json'}")
    return report


def _vision_report(cfg: DemoConfig, res: Any, run: Path, dataset: Path, train_s: float, collect_s: float,
                   eval_s: float, t_start: float) -> dict[str, Any]:
    """Steps 4-6 of the camera demo: the live hook, then ``OUT/report.json``."""
    from dfmp.deploy.features import checkpoint_features
    from dfmp.robots.spec import get_robot_spec
    from dfmp.train.checkpoint import features_json

    _say(f"live: dfmp deploy --sim --episodes {cfg.live_episodes}")
    t0 = time.perf_counter()
    live = live_deploy(cfg, run)
    saved = json.loads((run / "config.json").read_text())
    report = {
        **res.to_json(),
        "inference_ms_p50": res.inference_ms_p50,
        "train_wall_s": round(train_s, 1),
        **{k: live[k] for k in LIVE_KEYS},
        "live": {**live, "wall_s": round(time.perf_counter() - t0, 1)},
        "train_steps": cfg.steps,
        "preset": cfg.preset,
        "features": features_json(checkpoint_features(saved, get_robot_spec(cfg.robot))),
        "cameras": saved["shapes"]["cameras"],
        "image_size": saved["shapes"]["image_size"],
        "train_threads": cfg.threads,
        "dfmp": {"loss": cfg.loss, "label_sigma": cfg.label_sigma, "source": cfg.source, **sampling(cfg)},
        "collect_wall_s": round(collect_s, 1),
        "eval_wall_s": round(eval_s, 1),
        "total_wall_s": round(time.perf_counter() - t_start, 1),
        "dataset": str(dataset),
        "run": str(run),
        "task": cfg.task,
        "robot": cfg.robot,
    }
    out = Path(cfg.out)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    lo, hi = res.ci95
    ran = live["status"]
    if live.get("live_success_rate") is not None:
        ran = f"{live['live_success_rate']:.0%} of {cfg.live_episodes}"
        if live.get("sim_realtime_factor") is not None:
            ran += f", the sim at {live['sim_realtime_factor']:.0%} of real time"
    _say(f"camera DFMP (cameras + proprioception): success {res.success_rate:.0%} of {res.episodes} (95% CI "
         f"{lo:.0%}–{hi:.0%}); inference p50 {res.inference_ms_p50:.1f} ms; train {train_s:.0f} s; live: "
         f"{ran}; total {report['total_wall_s']:.0f} s")
    _say(f"files: dataset {dataset}, checkpoint {run}, report {out / 'report.json'}")
    return report
