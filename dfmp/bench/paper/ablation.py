"""Study 8: what makes ONE DFMP chunk, drawn from the learned posterior (temperature 1), coherent.

The factorized posterior draws every token of a chunk from its own categorical: with per-step bins a chunk at
temperature 1 carries independent per-token noise, which the demo hides with temperature 0.3 and by averaging
8 of 16 chunks. Each setting below changes one lever at a fixed budget (the profile's preset, steps, batch and
seed; DFMP's loss and label smoothing as in :func:`~dfmp.bench.paper.config.dfmp_settings`) and draws one chunk
per inference, as the baselines do. Levers: the sampling temperature; the exact jump and more Euler steps, or
fewer (each is one network call: the paper-size chunk's cost); the
mask source; training with random prefixes clamped (``prefix_train``: half the rows, so that the inpainting of a
plan's executed steps at inference is in distribution); confidence-ordered unmasking (:func:`~dfmp.train.policies.dfmp.flow.sample_tokens_confident`); a
tokenizer whose tokens are smooth in time (``dct``, :mod:`dfmp.train.tokenizers.dct`), with the U-Net over its
frequencies (``step`` layout) or in time (``spectral``). The baselines are trained
for DFMP's wall time (``cfg.baseline_steps``) and measured beside it.

Per setting: lock-step success on ``pick_place`` and ``avoid`` over ``cfg.ablation_trials`` episodes each (the same
seeds for every setting, Wilson 95 % intervals), the commanded joint targets' jerk at chunk boundaries and inside
chunks (``pick_place``), and ``cfg.rollouts`` rollouts from the one ``avoid`` state of the multimodality study:
side entropy [bits] and mode switches before the pillar.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.multimodality import checkpoint_rollouts, mode_summary
from dfmp.bench.paper.result import Provenance, StudyResult, Table, pct
from dfmp.bench.paper.study import study
from dfmp.bench.paper.workspace import EVAL_SEED_OFFSET, TrainedRun, Workspace
from dfmp.train.policies.dfmp.defaults import DEFAULTS as DFMP_DEFAULTS

Pairs = tuple[tuple[str, Any], ...]
T1: Pairs = (("temperature", 1.0),)
UNIFORM: Pairs = (("source", "uniform"),)
MASK: Pairs = (("source", "mask"),)
BIN: Pairs = (("decode_window", 0),)
"""Each token decodes to its bin (the rows before the local-mean decode; every row names its decode and annealing, so
that a change of DFMP's defaults does not change what a row measures)."""
FULL: Pairs = (("min_p", 0.0),)
"""Every draw from the whole posterior (the rows before min-p sampling)."""
SHARP: Pairs = (("decode_smooth", 0.0),)
"""The decoded chunk as drawn, not low-passed in time (the rows before ``decode_smooth``)."""
PLAIN: Pairs = (*BIN, ("choice_anneal", False), *FULL, *SHARP)


def annealed(unmask: str = "confidence") -> Pairs:
    """``unmask`` ordered unmasking with annealed choice noise at T 1 (``choice_anneal`` has no effect on "random")."""
    return (*T1, ("unmask", unmask), ("choice_anneal", True))


CONFIDENT: Pairs = annealed()
ANNEALED: Pairs = (*CONFIDENT, *FULL, *SHARP)
PREFIX_TRAINED: Pairs = (*MASK, ("prefix_train", 0.5))
"""The mask-source run trained with half its rows' tokens of a random prefix clamped to the truth."""


def local_mean(w: int | str, min_p: float = 0.0, smooth: float = 0.0, unmask: str = "confidence") -> Pairs:
    """Annealed confidence unmasking at T 1 (or ``unmask`` "peak" or "random" instead) with the local-mean decode over
    ±``w`` bins (and min-p sampling, and the decoded chunk low-passed in time by a Gaussian of ``smooth`` chunk steps)."""
    return (*annealed(unmask), ("min_p", min_p), ("decode_window", w), ("decode_smooth", smooth))


@dataclass(frozen=True)
class Setting:
    """One row: ``policy`` trained with ``train`` (DFMP config keys; ``tokenizer`` among them), sampled with ``sampling``."""

    label: str
    policy: str = "dfmp"
    train: Pairs = ()
    sampling: Pairs = ()

    @property
    def run_key(self) -> tuple[str, Pairs]:
        """Settings with the same key share one trained run."""
        return self.policy, self.train


def mean8_label(prefix_trained: bool = False, min_p: float | None = None, smooth: float | None = None,
                unmask: str = "confidence") -> str:
    """The label of a row with annealed ``unmask`` unmasking at T 1 (confidence or peak; or random) and the ±8
    local-mean decode: its run (prefix-trained or not), then its ``min_p`` and ``decode_smooth`` where given."""
    run = "bin, mask, prefix-trained" if prefix_trained else "bin, mask"
    order = "random" if unmask == "random" else f"{unmask} annealed"
    return (f"{run}, {order}, T 1, local mean ±8" + (f", min-p {min_p:g}" if min_p is not None else "")
            + (f", smooth {smooth:g}" if smooth is not None else ""))


DEFAULT_MIN_P = float(DFMP_DEFAULTS["min_p"])
"""DFMP's default ``min_p`` (:data:`dfmp.train.policies.dfmp.defaults.DEFAULTS`)."""
DEFAULT_SMOOTH = float(DFMP_DEFAULTS["decode_smooth"])
"""DFMP's default ``decode_smooth`` [chunk steps]."""
DEFAULT_LABEL = mean8_label(min_p=DEFAULT_MIN_P, smooth=DEFAULT_SMOOTH) + " (default)"
"""The row with DFMP's default sampling."""
MIN_PS = (0.05, 0.1, 0.2, 0.3, 0.5)
"""The min-p sampling values of the ablation (with the ±8 decode, on the default run)."""
SMOOTHS = (1.0, 2.0, 3.0)
"""The ``decode_smooth`` values of the ablation [chunk steps] besides the default (±8 decode, default min-p)."""
UNMASK_ORDERS = ("peak", "random")
"""The unmasking orders measured beside the default's (confidence) with the default decode, min-p and smoothing."""
PREFIX_TRAINED_LABEL = mean8_label(True, DEFAULT_MIN_P, DEFAULT_SMOOTH)
"""The default sampling on the run trained with random prefixes clamped (``prefix_train`` 0.5)."""

SETTINGS: tuple[Setting, ...] = (
    Setting("bin, uniform, T 0.3", train=UNIFORM, sampling=(("temperature", 0.3), *PLAIN)),
    Setting("bin, uniform, T 1", train=UNIFORM, sampling=(*T1, *PLAIN)),
    Setting("bin, uniform, T 1, exact jump, 20 steps", train=UNIFORM,
            sampling=(*T1, ("jump", "exact"), ("flow_steps", 20), *PLAIN)),
    Setting("bin, mask, T 1", train=MASK, sampling=(*T1, ("unmask", "random"), *PLAIN)),
    Setting("bin, mask, confidence, T 1", train=MASK, sampling=(*T1, ("unmask", "confidence"), *PLAIN)),
    Setting("bin, mask, confidence annealed, T 1", train=MASK, sampling=(*ANNEALED, *BIN)),
    Setting("bin, mask, confidence annealed, T 1, 8 steps", train=MASK, sampling=(*ANNEALED, *BIN, ("flow_steps", 8))),
    Setting("bin, mask, confidence annealed, T 1, 6 steps", train=MASK, sampling=(*ANNEALED, *BIN, ("flow_steps", 6))),
    Setting("bin, mask, confidence annealed, T 1, local mean ±2", train=MASK, sampling=local_mean(2)),
    Setting("bin, mask, confidence annealed, T 1, local mean ±4", train=MASK, sampling=local_mean(4)),
    Setting(mean8_label(), train=MASK, sampling=local_mean(8)),
    *(Setting(mean8_label(min_p=m), train=MASK, sampling=local_mean(8, m)) for m in sorted({*MIN_PS, DEFAULT_MIN_P})),
    *(Setting(DEFAULT_LABEL if z == DEFAULT_SMOOTH else mean8_label(min_p=DEFAULT_MIN_P, smooth=z),
              train=MASK, sampling=local_mean(8, DEFAULT_MIN_P, z)) for z in sorted({*SMOOTHS, DEFAULT_SMOOTH})),
    *(Setting(mean8_label(min_p=DEFAULT_MIN_P, smooth=DEFAULT_SMOOTH, unmask=u), train=MASK,
              sampling=local_mean(8, DEFAULT_MIN_P, DEFAULT_SMOOTH, u)) for u in UNMASK_ORDERS),
    Setting("bin, mask, confidence annealed, T 1, local mean ±16", train=MASK, sampling=local_mean(16)),
    Setting("bin, mask, confidence annealed, T 1, posterior mean", train=MASK, sampling=local_mean(1024)),
    Setting("bin, mask, confidence annealed, T 1, mode mean", train=MASK, sampling=local_mean("mode")),
    Setting("bin, mask, confidence annealed, T 1, mode mean, 4 steps", train=MASK,
            sampling=(*local_mean("mode"), ("flow_steps", 4))),
    Setting("bin, mask, confidence annealed, T 1, local mean ±8, 4 steps", train=MASK,
            sampling=(*local_mean(8), ("flow_steps", 4))),
    Setting("bin, mask, confidence annealed, T 1, posterior mean, 4 steps", train=MASK,
            sampling=(*local_mean(1024), ("flow_steps", 4))),
    Setting("bin, mask, confidence annealed, T 1, posterior mean, 6 steps", train=MASK,
            sampling=(*local_mean(1024), ("flow_steps", 6))),
    Setting("bin, mask, prefix-trained, confidence annealed, T 1", train=PREFIX_TRAINED,
            sampling=(*ANNEALED, *BIN)),
    Setting(mean8_label(True), train=PREFIX_TRAINED, sampling=local_mean(8)),
    Setting(mean8_label(True, DEFAULT_MIN_P), train=PREFIX_TRAINED, sampling=local_mean(8, DEFAULT_MIN_P)),
    Setting(PREFIX_TRAINED_LABEL, train=PREFIX_TRAINED, sampling=local_mean(8, DEFAULT_MIN_P, DEFAULT_SMOOTH)),
    Setting("bin, mask, confidence, T 0.3", train=MASK, sampling=(("temperature", 0.3), ("unmask", "confidence"), *PLAIN)),
    Setting("dct, mask, confidence, T 1", train=(("tokenizer", "dct"), *MASK),
            sampling=(*T1, ("unmask", "confidence"), *PLAIN)),
    Setting("dct spectral, mask, confidence, T 1", train=(("tokenizer", "dct"), *MASK, ("token_layout", "spectral")),
            sampling=(*T1, ("unmask", "confidence"), *PLAIN)),
    Setting("flow", policy="flow"),
    Setting("diffusion", policy="diffusion"),
    Setting("imle", policy="imle"),
)
"""The ablation's rows, DFMP's first; the bench's own DFMP run (the success study's) is the ``bin, uniform`` one."""

TASKS = ("pick_place", "avoid")


def settings(cfg: PaperConfig) -> tuple[Setting, ...]:
    """The rows for this profile's policies."""
    return tuple(s for s in SETTINGS if s.policy in cfg.policies)


def run_name(s: Setting) -> str | None:
    """The run folder's label: None (the workspace's default) for a run without extra keys."""
    return None if not s.train else s.policy + "-" + "-".join(f"{k}{v}" for k, v in s.train)


def train(ws: Workspace, task: str, s: Setting) -> TrainedRun:
    """The (cached) run of setting ``s`` on ``task``."""
    keys = dict(s.train)
    tokenizer = keys.pop("tokenizer", None)
    return ws.train(task, s.policy, tokenizer=tokenizer, overrides=keys or None, name=run_name(s))


def measure(cfg: PaperConfig, ws: Workspace, task: str, group: tuple[Setting, ...]) -> str:
    """Train the run shared by ``group`` on ``task``, then evaluate every setting of it (and, on ``avoid``, roll it
    out from the one state); everything lands in the cache. Returns the run's label."""
    run = train(ws, task, group[0])
    for s in group:
        ws.evaluate(run.final, task, cfg.ablation_trials, sampling=dict(s.sampling) or None)
        if task == "avoid":
            checkpoint_rollouts(cfg, ws, run.final, dict(s.sampling) or None)
    return run.label


def groups(cfg: PaperConfig) -> list[tuple[Setting, ...]]:
    """The settings grouped by trained run, in row order."""
    out: dict[tuple, list[Setting]] = {}
    for s in settings(cfg):
        out.setdefault(s.run_key, []).append(s)
    return [tuple(g) for g in out.values()]


def _ci(ev: dict) -> str:
    lo, hi = ev["ci95"]
    return f"{100 * lo:.0f}–{100 * hi:.0f}"


@study("ablation", section=8, priority=7, title="Coherent single chunks (DFMP ablation)",
       claim="One DFMP chunk drawn from the learned posterior (temperature 1, no consensus averaging) is coherent: "
             "it succeeds at least as often as the best baseline and keeps both avoid modes.")
def run(cfg: PaperConfig, ws: Workspace) -> StudyResult:
    from dfmp.deploy.eval import wilson_interval

    t0 = time.perf_counter()
    n = cfg.ablation_trials
    rows, data = [], {}
    for s in settings(cfg):
        cell: dict[str, Any] = {"policy": s.policy, "train": dict(s.train), "sampling": dict(s.sampling)}
        train_s = []
        for task in TASKS:
            r = train(ws, task, s)
            ev = ws.evaluate(r.final, task, n, sampling=dict(s.sampling) or None)
            cell[task] = {k: ev[k] for k in ("successes", "episodes", "ci95", "jerk_boundary_rad_s3",
                                             "jerk_interior_rad_s3", "inference_ms_p50", "switch", "per_episode")}
            cell[task]["train_s"] = float(sum(r.slice_wall_s))
            cell[task]["steps"] = r.final.step
            train_s.append(cell[task]["train_s"])
            if task == "avoid":
                cell["modes"] = mode_summary(checkpoint_rollouts(cfg, ws, r.final, dict(s.sampling) or None))
        both = cell["pick_place"]["successes"] + cell["avoid"]["successes"]
        cell["pooled"] = {"successes": both, "trials": 2 * n, "ci95": list(wilson_interval(both, 2 * n))}
        data[s.label] = cell
        pp, av, m = cell["pick_place"], cell["avoid"], cell["modes"]
        rows.append((s.label, pct(pp["successes"], n), _ci(pp), pct(av["successes"], n), _ci(av),
                     f"{m['left']}/{m['right']}/{m['none']}", f"{m['side_entropy']:.2f}", f"{m['switched']}/{m['n']}",
                     f"{pp['jerk_boundary_rad_s3']:.0f} / {pp['jerk_interior_rad_s3']:.0f}",
                     pp["switch"], f"{pp['steps']} / {av['steps']}", f"{train_s[0]:.0f} / {train_s[1]:.0f}",
                     f"{pp['inference_ms_p50']:.1f}"))
    return StudyResult(
        name="ablation",
        tables=(Table(f"One chunk per inference, lock-step, the same {n} episode seeds per task for every row (Wilson 95 % "
                      f"interval, %); sides L/R/none, side entropy and mode switches of {cfg.rollouts} rollouts from the one "
                      "avoid state; jerk of the commanded joint targets on pick_place at chunk boundaries / inside chunks "
                      "[rad/s³]; chunk switching (auto: prefix where the policy continues plans); training steps and wall time "
                      "pick_place / avoid; median chunk inference",
                      ("setting", "pick_place", "95 % CI", "avoid", "95 % CI", "sides L/R/none", "side entropy",
                       "switched", "jerk boundary / interior", "switching", "steps", "train s", "inference ms"),
                      tuple(rows)),),
        findings=tuple(findings(cfg, data)),
        notes=("DFMP rows: bin or dct tokenizer at V = the profile's vocabulary, uniform or mask source, trained with the "
               "profile's DFMP loss and label smoothing; T = sampling temperature of every Euler step (1 = the learned "
               "posterior); confidence = confidence-ordered unmasking; min-p m = every draw leaves out the values below m "
               "times its most probable one (min-p sampling; the rows without it draw from the whole posterior); "
               "prefix-trained = half the training rows with the "
               "tokens of a random prefix clamped to the truth (prefix_train 0.5); one chunk per inference, no consensus "
               "averaging.",
               "Baselines: trained for the steps in the table, chosen so that their training took DFMP's wall time "
               "(PaperConfig.baseline_steps; the table prints what it took here).",
               "Episode seeds are shared by every row (paired), so a row-to-row difference is not episode luck."),
        provenance=Provenance(cfg.command() + " --only ablation", f"collection seeds {cfg.seed}..{cfg.seed + cfg.episodes - 1}, "
                              f"training seed {cfg.seed}, evaluation master seed {cfg.seed + EVAL_SEED_OFFSET}",
                              f"{cfg.episodes} demonstrations per task; {n} evaluation episodes per task and row; "
                              f"{cfg.rollouts} avoid rollouts per row", ws.hardware, time.perf_counter() - t0),
        data=data,
    )


def findings(cfg: PaperConfig, data: dict[str, dict]) -> list[str]:
    """The best DFMP single-chunk setting at temperature 1 against the best baseline, with what the intervals say
    (the paired difference on the shared episode seeds, :func:`~dfmp.deploy.eval.paired_difference_interval`)."""
    from dfmp.deploy.eval import paired_difference_interval

    dfmp = {k: v for k, v in data.items() if v["policy"] == "dfmp"}
    base = {k: v for k, v in data.items() if v["policy"] != "dfmp"}
    if not dfmp:
        return []
    out = []
    t1 = {k: v for k, v in dfmp.items() if v["sampling"].get("temperature", 1.0) == 1.0} or dfmp
    best = max(t1, key=lambda k: (t1[k]["pooled"]["successes"], t1[k]["modes"]["side_entropy"]))
    b = t1[best]
    out.append(f"Best DFMP setting at temperature 1 (pooled over both tasks): {best} — pick_place "
               f"{pct(b['pick_place']['successes'], b['pick_place']['episodes'])}, avoid "
               f"{pct(b['avoid']['successes'], b['avoid']['episodes'])}, side entropy {b['modes']['side_entropy']:.2f} bit, "
               f"switched {b['modes']['switched']}/{b['modes']['n']}.")
    for task in TASKS:
        if not base:
            break
        top = max(base, key=lambda k: base[k][task]["successes"])
        d, o = b[task], base[top][task]
        lo_d, hi_d = d["ci95"]
        lo_o, hi_o = o["ci95"]
        if len(d.get("per_episode", ())) == len(o.get("per_episode", ())) > 0:  # the same seeds: a paired verdict
            delta, lo, hi = paired_difference_interval(d["per_episode"], o["per_episode"])
            verdict = "ahead of" if lo > 0 else "behind" if hi < 0 else "level with"
            paired = f"; paired difference {100 * delta:+.0f} points (95 % interval {100 * lo:+.0f} to {100 * hi:+.0f})"
        else:
            verdict = ("ahead of" if lo_d > hi_o else "behind" if hi_d < lo_o else
                       "level with (the intervals overlap)" if d["successes"] != o["successes"] else "tied with")
            paired = ""
        out.append(f"{task}: {best} is {verdict} the best baseline ({top}): {pct(d['successes'], d['episodes'])} "
                   f"({100 * lo_d:.0f}–{100 * hi_d:.0f} %) vs {pct(o['successes'], o['episodes'])} "
                   f"({100 * lo_o:.0f}–{100 * hi_o:.0f} %){paired}, training {d['train_s']:.0f} s vs {o['train_s']:.0f} s.")
    ref = "bin, uniform, T 1"
    if ref in dfmp and best != ref:
        r = dfmp[ref]
        out.append(f"Against the plain posterior draw ({ref}: pick_place {r['pick_place']['successes']}/{r['pick_place']['episodes']}, "
                   f"avoid {r['avoid']['successes']}/{r['avoid']['episodes']}, boundary jerk "
                   f"{r['pick_place']['jerk_boundary_rad_s3']:.0f} rad/s³), {best} has boundary jerk "
                   f"{b['pick_place']['jerk_boundary_rad_s3']:.0f} rad/s³ and interior jerk "
                   f"{b['pick_place']['jerk_interior_rad_s3']:.0f} (vs {r['pick_place']['jerk_interior_rad_s3']:.0f}).")
    return out
