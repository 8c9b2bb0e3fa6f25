"""Study 2, the paper's Fig. 5: do the policies keep both ways around the ``avoid`` pillar?

Every policy (trained on ``avoid`` demonstrations that go left or right with probability 1/2)
is rolled out ``cfg.rollouts`` times from ONE initial state (the task reset with a fixed seed);
only the sampling noise changes between rollouts (noise seed i for rollout i). The scripted
expert is rolled out the same way as the reference (its side drawn with rng i). Outcome of a
rollout: ``left`` / ``right`` (the side of the pillar the TCP passed, for a successful rollout)
or ``failed``. The TCP path (x, y) [m] of every rollout is plotted from above.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from typing import Any

import numpy as np

from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.result import Figure, Provenance, StudyResult, Table, figure_path
from dfmp.bench.paper.study import study
from dfmp.bench.paper.workspace import Checkpoint, Workspace, run_tag, torch_threads

TASK = "avoid"
START_SEED = 424_242
"""Task seed of the one initial state every rollout starts from."""
OUTCOMES = ("left", "right", "failed")
DFMP_T1 = "dfmp-T1"
VARIANTS: dict[str, tuple[str, dict[str, float]]] = {DFMP_T1: ("dfmp", {"temperature": 1.0})}
"""Extra actors: the same final checkpoint with other sampling settings (DFMP's runs sample at the demo's
temperature 0.3; at temperature 1 the CTMC draws from the learned distribution itself)."""


class _FixedStartActor:
    """Wraps an actor: the episode seed picks the initial state only; the actor's own noise seed is
    ``noise_seed``. Records the TCP position (3,) [m] at every tick."""

    def __init__(self, actor: Any, task: Any) -> None:
        self.actor, self.task = actor, task
        self.noise_seed = 0
        self.path: list[np.ndarray] = []

    def reset(self, seed: int) -> None:
        self.path = []
        if hasattr(self.actor, "reset"):
            self.actor.reset(self.noise_seed)

    def act(self, obs: dict[str, np.ndarray], t_s: float) -> tuple[np.ndarray, np.ndarray]:
        self.path.append(self.task.tcp_xyz()[:2].copy())
        return self.actor.act(obs, t_s)


def sampling_label(opts: dict[str, float]) -> str:
    """``{"temperature": 1.0}`` -> ``temperature 1``."""
    return ", ".join(f"{k} {x:g}" for k, x in opts.items())


def _policy_actor(ckpt: Checkpoint, task: Any, robot: str, device: str, sampling: dict[str, float] | None = None,
                  latency_steps: int = 0, switch: str | None = None, blend_steps: int = 0) -> Any:
    """The deploy components for ``ckpt`` as a lock-step actor, exactly as ``dfmp.deploy.eval.evaluate`` builds them
    (``sampling``: :meth:`InferencePolicy.set_sampling` options; ``latency_steps`` [ticks], ``switch`` (None:
    auto) and ``blend_steps`` [ticks] as ``dfmp eval --latency-steps --switch --blend``)."""
    from dfmp.clock import NS_PER_S
    from dfmp.deploy.controller import Controller, ControllerConfig
    from dfmp.deploy.eval import PolicyActor
    from dfmp.deploy.runner import PolicyRunner
    from dfmp.deploy.scheduler import SchedulerConfig, resolve_switch
    from dfmp.messages import ActionSpace
    from dfmp.robots.spec import get_robot_spec
    from dfmp.train.inference import InferencePolicy

    policy = InferencePolicy.load(ckpt.path, device=device)
    if sampling:
        policy.set_sampling(sampling)
    spec = get_robot_spec(robot)
    hz = float(policy.config.get("control_hz") or 30.0)
    space = ActionSpace[(policy.action_space or "joint").upper()]
    ctrl = Controller(spec, ControllerConfig(hz=hz, action_space=space, chunk_timeout_s=3600.0,
                                             scheduler=SchedulerConfig(mode=resolve_switch(switch, policy.supports_prefix, auto_prefix=policy.prefix_by_default),
                                                                       max_chunks=16, blend_steps=int(blend_steps))),
                      ik=task.ik)
    return PolicyActor(PolicyRunner(policy, int(round(NS_PER_S / hz)), space), ctrl, spec, int(latency_steps), hz)


class _Expert:
    """The scripted expert as an actor whose side is drawn with ``np.random.default_rng(noise_seed)``."""

    def __init__(self, task: Any) -> None:
        self.task, self._inner = task, None

    def reset(self, noise_seed: int) -> None:
        self._inner = self.task.expert(np.random.default_rng(noise_seed))

    def act(self, obs: dict[str, np.ndarray], t_s: float) -> tuple[np.ndarray, np.ndarray]:
        return self._inner.act(obs, t_s)


def rollouts(actor: Any, task: Any, n: int, max_steps: int | None) -> dict[str, Any]:
    """``n`` rollouts of ``actor`` from the fixed start: outcomes, sides taken and TCP paths."""
    from dfmp.sim.rollout import rollout

    wrapped = _FixedStartActor(actor, task)
    outcomes, sides, paths = [], [], []
    for i in range(n):
        wrapped.noise_seed = i
        r = rollout(task, wrapped, START_SEED, max_steps)
        sides.append(r.mode or "none")
        outcomes.append((r.mode or "failed") if r.success else "failed")
        paths.append(np.round(np.stack(wrapped.path), 4).tolist())
    return {"outcomes": outcomes, "sides": sides, "paths": paths}


def plot(results: dict[str, dict], path, n: int) -> None:
    """Top view of every rollout's TCP path per policy (colour = outcome), with pillar and goal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from dfmp.sim.tasks.avoid import GOAL_XYZ_M, OBSTACLE_HALF_M, OBSTACLE_XY_M

    colour = {"left": "tab:blue", "right": "tab:orange", "failed": "tab:red"}
    fig, axes = plt.subplots(1, len(results), figsize=(2.6 * len(results), 3.6), dpi=120, sharey=True)
    for ax, (name, res) in zip(np.atleast_1d(axes), results.items(), strict=True):
        ax.add_patch(Rectangle((OBSTACLE_XY_M[0] - OBSTACLE_HALF_M[0], OBSTACLE_XY_M[1] - OBSTACLE_HALF_M[1]),
                               2 * OBSTACLE_HALF_M[0], 2 * OBSTACLE_HALF_M[1], color="0.4"))
        for p, o in zip(res["paths"], res["outcomes"], strict=True):
            p = np.asarray(p)
            ax.plot(p[:, 0], p[:, 1], color=colour[o], alpha=0.5, lw=0.8)
        ax.plot(*GOAL_XYZ_M[:2], "g*", ms=10)
        c = Counter(res["outcomes"])
        ax.set_title(f"{name}\nL {c['left']} / R {c['right']} / fail {c['failed']}", fontsize=8)
        ax.set_xlabel("x [m]")
        ax.set_aspect("equal")
        ax.set_xlim(0.25, 0.72)
        ax.set_ylim(-0.25, 0.25)
    np.atleast_1d(axes)[0].set_ylabel("y [m]")
    fig.suptitle(f"avoid: {n} rollouts from one initial state", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path)
    plt.close(fig)


def plot_histogram(results: dict[str, dict], path) -> None:
    """Grouped bars: left / right / failed counts per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(6.0, 3.4), dpi=120)
    for j, o in enumerate(OUTCOMES):
        ax.bar(x + (j - 1) * 0.27, [Counter(results[n]["outcomes"])[o] for n in names], 0.27, label=o)
    ax.set_xticks(x, names)
    ax.set_ylabel("rollouts")
    ax.legend()
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


SWITCH_Y_M = 0.03
"""A rollout has switched sides when its TCP was beyond +3 cm and beyond -3 cm in y before the pillar."""
WIDE_SWITCH_Y_M = 0.06
"""The same beyond ±6 cm: a switch after the arm had committed to a side (the fixed start lies 2.4 cm right of the
pillar's axis, so a dither of under 1 cm at the first chunk already counts at ±3 cm)."""


def switched_sides(path: list[list[float]], threshold_m: float = SWITCH_Y_M) -> bool:
    """Whether a TCP path (T, 2) [m] went to both sides (|y| > ``threshold_m``) while still before the pillar's x:
    the chunk-to-chunk mode switching that temporal consistency is meant to prevent."""
    from dfmp.sim.tasks.avoid import OBSTACLE_HALF_M, OBSTACLE_XY_M

    p = np.asarray(path)
    if p.size == 0:
        return False
    before = p[p[:, 0] < OBSTACLE_XY_M[0] - OBSTACLE_HALF_M[0]]
    y = before[:, 1] - OBSTACLE_XY_M[1]
    return bool((y > threshold_m).any() and (y < -threshold_m).any())


def _entropy_bits(c: Counter) -> float:
    """Entropy [bits] of the left/right split of the successful rollouts (1 = an even split, 0 = one mode)."""
    k = np.array([c["left"], c["right"]], dtype=float)
    if k.sum() == 0:
        return 0.0
    q = k[k > 0] / k.sum()
    return abs(float(-(q * np.log2(q)).sum()))


def checkpoint_rollouts(cfg: PaperConfig, ws: Workspace, ckpt: Checkpoint, sampling: dict[str, Any] | None = None,
                        n: int | None = None, latency_steps: int = 0, switch: str | None = None,
                        blend_steps: int = 0) -> dict[str, Any]:
    """``n`` (default ``cfg.rollouts``) rollouts of ``ckpt`` with ``sampling`` (and ``latency_steps`` [ticks], chunk
    ``switch``, switch blend ``blend_steps`` [ticks]) from the fixed ``avoid`` start, cached beside the checkpoint:
    ``{"outcomes", "sides", "paths"}``."""
    from dfmp.sim.tasks import make_task

    n = int(n or cfg.rollouts)
    sampling = ckpt.sampling_with(sampling)
    tag = run_tag(sampling, latency_steps, switch, blend_steps)
    path = ckpt.path / f"modes-n{n}-s{START_SEED}-t{cfg.eval_max_steps or 'task'}{tag}.json"
    if path.exists():
        return json.loads(path.read_text())
    task = make_task(TASK, robot=cfg.robot)
    try:
        actor = _policy_actor(ckpt, task, cfg.robot, cfg.device, sampling, latency_steps, switch, blend_steps)
        ws.log(f"multimodality: {n} rollouts of {ckpt.path.parent.name}@{ckpt.step}{tag.replace('-', ' ')} from one {TASK} state")
        with torch_threads(1):
            out = rollouts(actor, task, n, cfg.eval_max_steps)
    finally:
        task.close()
    path.write_text(json.dumps(out))
    return out


def mode_summary(res: dict[str, Any]) -> dict[str, Any]:
    """Successes, sides passed (L/R/none), side entropy [bits] and switches (at ±3 cm, and ``switched_wide`` at ±6 cm:
    :data:`WIDE_SWITCH_Y_M`) of :func:`rollouts`' output."""
    sides, outcomes = Counter(res["sides"]), Counter(res["outcomes"])
    return {"n": len(res["sides"]), "successes": outcomes["left"] + outcomes["right"], "left": sides["left"],
            "right": sides["right"], "none": sides["none"], "side_entropy": _entropy_bits(sides),
            "switched": sum(switched_sides(p) for p in res["paths"]),
            "switched_wide": sum(switched_sides(p, WIDE_SWITCH_Y_M) for p in res["paths"])}


def actor_rollouts(cfg: PaperConfig, ws: Workspace, name: str) -> dict[str, Any]:
    """``cfg.rollouts`` rollouts of ``name`` (a policy's final avoid checkpoint, a :data:`VARIANTS` name, or
    ``expert``) from the fixed start, cached: ``{"outcomes", "sides", "paths"}``."""
    from dfmp.sim.tasks import make_task

    n = cfg.rollouts
    policy, sampling = VARIANTS.get(name, (name, {}))
    key = f"modes-{name}-n{n}-s{START_SEED}-t{cfg.eval_max_steps or 'task'}"
    ck = None if name == "expert" else ws.train(TASK, policy).final
    if ck is not None:  # the run and the settings it is sampled with (a changed sampling default is a new entry)
        key += f"-{ck.path.parent.name}{run_tag(ck.sampling_with(sampling))}"

    def compute() -> dict:
        task = make_task(TASK, robot=cfg.robot)
        try:
            actor = (_Expert(task) if ck is None else
                     _policy_actor(ck, task, cfg.robot, cfg.device, ck.sampling_with(sampling)))
            ws.log(f"multimodality: {n} rollouts of {name} from one {TASK} state")
            with torch_threads(1):
                return rollouts(actor, task, n, cfg.eval_max_steps)
        finally:
            task.close()

    return ws.cached(key, compute)


@study("multimodality", section=2, priority=4, title="Multimodality (paper Fig. 5)",
       claim="DFMP keeps both behaviour modes (left and right of the obstacle) where continuous Flow Matching collapses to one.")
def run(cfg: PaperConfig, ws: Workspace) -> StudyResult:
    t0 = time.perf_counter()
    n = cfg.rollouts
    variants = [v for v, (base, _) in VARIANTS.items() if base in cfg.policies]
    results = {name: actor_rollouts(cfg, ws, name) for name in ("expert", *cfg.policies, *variants)}
    counts = {k: Counter(v["outcomes"]) for k, v in results.items()}
    sides = {k: Counter(v["sides"]) for k, v in results.items()}
    ent = {k: _entropy_bits(c) for k, c in counts.items()}
    side_ent = {k: _entropy_bits(c) for k, c in sides.items()}
    switches = {k: sum(switched_sides(p) for p in v["paths"]) for k, v in results.items()}
    rows = [(k, str(c["left"]), str(c["right"]), str(c["failed"]), f"{ent[k]:.2f}",
             f"{sides[k]['left']}/{sides[k]['right']}/{sides[k]['none']}", f"{side_ent[k]:.2f}", f"{switches[k]}/{n}")
            for k, c in counts.items()]
    traj_png = figure_path(ws.figures_dir, "multimodality_paths.png")
    hist_png = figure_path(ws.figures_dir, "multimodality_histogram.png")
    plot(results, traj_png, n)
    plot_histogram(results, hist_png)
    succ = {k: c["left"] + c["right"] for k, c in counts.items()}
    both = [k for k in cfg.policies if counts[k]["left"] and counts[k]["right"]]
    findings = [
        f"From one avoid state, {', '.join(both) or 'no policy'} succeeded on both sides; successes "
        + ", ".join(f"{k} {succ[k]}/{n}" for k in cfg.policies) + f" (expert {succ['expert']}/{n}).",
        "Side of the pillar passed by all rollouts, successful or not (entropy, 1 bit = even split): "
        + ", ".join(f"{k} {sides[k]['left']}L/{sides[k]['right']}R ({side_ent[k]:.2f})" for k in cfg.policies)
        + f"; expert {sides['expert']['left']}L/{sides['expert']['right']}R.",
        "Rollouts that went to both sides before reaching the pillar (switched mode between chunks): "
        + ", ".join(f"{k} {switches[k]}/{n}" for k in cfg.policies) + f" (expert {switches['expert']}/{n}).",
    ]
    for v in variants:
        base, opts = VARIANTS[v]
        findings.append(f"The same {base} checkpoint sampled at {sampling_label(opts)} ({v}): {succ[v]}/{n} successes, sides "
                        f"{sides[v]['left']}L/{sides[v]['right']}R ({side_ent[v]:.2f} bit), switched {switches[v]}/{n}; "
                        f"at its own settings {succ[base]}/{n}, {sides[base]['left']}L/{sides[base]['right']}R "
                        f"({side_ent[base]:.2f} bit), switched {switches[base]}/{n}.")
    return StudyResult(
        name="multimodality",
        tables=(Table(f"{n} rollouts from one {TASK} initial state (task seed {START_SEED}); outcome = side passed for a "
                      "success, else failed; mode entropy of the successes [bits]; side passed by every rollout "
                      "(none = never reached the pillar) and its entropy; rollouts that were beyond ±3 cm on both sides "
                      "before the pillar (switched)",
                      ("actor", "left", "right", "failed", "entropy", "sides L/R/none (all)", "side entropy", "switched"),
                      tuple(rows)),),
        figures=(Figure(str(hist_png), "Left / right / failed per policy (one initial state)."),
                 Figure(str(traj_png), "TCP paths from above; pillar grey, goal green; blue left, orange right, red failed.")),
        findings=tuple(findings),
        notes=("The final checkpoint of each policy's avoid run (the one in the success study) is used.",
               *(f"{v}: the {VARIANTS[v][0]} checkpoint with sampling {sampling_label(VARIANTS[v][1])}." for v in variants)),
        provenance=Provenance(cfg.command(), f"task seed {START_SEED}; noise seeds 0..{n - 1}; training seed {cfg.seed}",
                              f"{n} rollouts per policy; {cfg.episodes} demonstrations", ws.hardware, time.perf_counter() - t0),
        data={"counts": {k: dict(c) for k, c in counts.items()}, "entropy": ent, "side_entropy": side_ent,
              "switched": switches, "variants": variants,
              "sides": {k: dict(c) for k, c in sides.items()}},
    )
