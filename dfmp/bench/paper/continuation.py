"""Study 9: continuing a plan under inference latency — DFMP's prefix inpainting against replace, temporal
ensembling and real-time chunking for the flow baseline.

With a delay of L control ticks (``dfmp eval --latency-steps L``: the chunk that answers an observation lands L
ticks later, the plan in force meanwhile keeps running) the new chunk's first L + T_o - 1 rows are already
history when it lands. Schemes (:class:`dfmp.deploy.scheduler.SwitchMode`):

- ``prefix`` — DFMP: those rows' tokens are clamped during the Euler steps (inpainting in token space); flow:
  they are inpainted during the ODE solve (real-time chunking, hard mask: :mod:`dfmp.train.policies.flow`);
- ``replace`` — the new chunk takes over where it lands, whatever it planned for the past rows;
- ``ensemble`` — ACT's temporal ensembling of every chunk covering the tick;
- ``+ blend`` — prefix or replace with the scheduler's switch blend (``dfmp eval --blend``): the command eases from
  the executed motion onto the new chunk over :data:`BLEND_STEPS` ticks, on a cosine ramp.

DFMP is the ablation's :data:`DFMP_SETTING` run and its :data:`PREFIX_TRAINED_SETTING` run (trained with random
prefixes clamped, so that the clamped rows of a late chunk are in its training distribution), flow the ablation's flow
run (all cached there). Per scheme and
delay: lock-step success on ``pick_place`` and ``avoid`` over ``cfg.ablation_trials`` episodes (same seeds), the
commanded joint targets' jerk at chunk boundaries (``pick_place``), and mode switches before the pillar in
``cfg.rollouts`` rollouts from the one ``avoid`` state.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from dfmp.bench.paper import ablation
from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.multimodality import checkpoint_rollouts, mode_summary
from dfmp.bench.paper.result import Figure, Provenance, StudyResult, Table, figure_path, pct
from dfmp.bench.paper.study import study
from dfmp.bench.paper.workspace import EVAL_SEED_OFFSET, Workspace

LATENCIES = (0, 3, 6, 10)
"""Simulated inference delays [control ticks at 30 Hz: 0, 100, 200, 333 ms]."""
DFMP_SETTING = ablation.DEFAULT_LABEL
"""The ablation row whose DFMP run and sampling continue plans here (per-step tokens, so a prefix can be clamped)."""
PREFIX_TRAINED_SETTING = ablation.PREFIX_TRAINED_LABEL
"""The same DFMP trained with half its rows' tokens of a random prefix clamped to the truth (``prefix_train`` 0.5)."""
TARGET_LATENCY = 6
BLEND_STEPS = 4
"""The switch blend of the ``+ blend`` schemes [ticks] (:class:`dfmp.deploy.scheduler.SchedulerConfig`): the command
eases from the executed motion onto a new chunk over 4 ticks (133 ms)."""


@dataclass(frozen=True)
class Scheme:
    """A policy (an ablation row), the chunk switching it runs with and the switch blend [ticks] (0: none)."""

    label: str
    setting: str
    switch: str
    blend: int = 0


SCHEMES: tuple[Scheme, ...] = (
    Scheme("dfmp prefix (inpainting)", DFMP_SETTING, "prefix"),
    Scheme("dfmp prefix-trained, prefix (inpainting)", PREFIX_TRAINED_SETTING, "prefix"),
    Scheme(f"dfmp prefix + blend {BLEND_STEPS}", DFMP_SETTING, "prefix", BLEND_STEPS),
    Scheme(f"dfmp prefix-trained, prefix + blend {BLEND_STEPS}", PREFIX_TRAINED_SETTING, "prefix", BLEND_STEPS),
    Scheme("dfmp replace", DFMP_SETTING, "replace"),
    Scheme("dfmp ensemble", DFMP_SETTING, "ensemble"),
    Scheme("flow RTC (inpainting)", "flow", "prefix"),
    Scheme("flow replace", "flow", "replace"),
    Scheme("flow ensemble", "flow", "ensemble"),
    Scheme(f"flow replace + blend {BLEND_STEPS}", "flow", "replace", BLEND_STEPS),
)


def schemes(cfg: PaperConfig) -> tuple[Scheme, ...]:
    rows = {s.label: s for s in ablation.settings(cfg)}
    return tuple(s for s in SCHEMES if s.setting in rows)


def _setting(label: str) -> ablation.Setting:
    return next(s for s in ablation.SETTINGS if s.label == label)


def measure(cfg: PaperConfig, ws: Workspace, scheme: str, latency: int) -> dict[str, Any]:
    """Success on both tasks, boundary jerk and avoid mode switches of ``scheme`` at ``latency`` ticks (cached)."""
    sc = next(s for s in SCHEMES if s.label == scheme)
    st = _setting(sc.setting)
    sampling = dict(st.sampling) or None
    out: dict[str, Any] = {}
    for task in ablation.TASKS:
        ck = ablation.train(ws, task, st).final
        ev = ws.evaluate(ck, task, cfg.ablation_trials, sampling=sampling, latency_steps=latency, switch=sc.switch,
                         blend_steps=sc.blend)
        out[task] = {k: ev[k] for k in ("successes", "episodes", "ci95", "jerk_boundary_rad_s3", "jerk_interior_rad_s3")}
        if task == "avoid":
            out["modes"] = mode_summary(checkpoint_rollouts(cfg, ws, ck, sampling, latency_steps=latency, switch=sc.switch,
                                                            blend_steps=sc.blend))
    return out


def plot(data: dict[str, dict[int, dict]], path) -> None:
    """Success on each task and boundary jerk against latency, one line per scheme."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12.0, 4.2), dpi=120)
    for label, by_lat in data.items():
        lats = sorted(by_lat)
        style = "-" if label.startswith("dfmp") else "--"
        for ax, task in zip(axes[:2], ablation.TASKS, strict=True):
            ax.plot(lats, [100 * by_lat[x][task]["successes"] / by_lat[x][task]["episodes"] for x in lats], style,
                    marker="o", label=label)
        axes[2].plot(lats, [by_lat[x]["pick_place"]["jerk_boundary_rad_s3"] for x in lats], style, marker="o", label=label)
    for ax, task in zip(axes[:2], ablation.TASKS, strict=True):
        ax.set_title(f"{task}: success", fontsize=9)
        ax.set_ylabel("success [%]")
        ax.set_ylim(-3, 103)
    axes[2].set_title("pick_place: jerk at chunk boundaries", fontsize=9)
    axes[2].set_ylabel("jerk [rad/s³]")
    axes[2].set_yscale("log")
    for ax in axes:
        ax.set_xlabel("inference latency [control ticks, 30 Hz]")
        ax.set_xticks(LATENCIES)
        ax.grid(True, alpha=0.3)
    handles, labels = axes[2].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7, frameon=False)  # below: no line hidden
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path)
    plt.close(fig)


@study("continuation", section=9, priority=8, title="Continuation under latency",
       claim="Under inference latency, DFMP's prefix inpainting keeps success near its zero-latency value and has the "
             "smoothest chunk boundaries of the compared schemes (replace, temporal ensembling, flow with real-time chunking).")
def run(cfg: PaperConfig, ws: Workspace) -> StudyResult:
    t0 = time.perf_counter()
    n = cfg.ablation_trials
    data = {s.label: {lat: measure(cfg, ws, s.label, lat) for lat in LATENCIES} for s in schemes(cfg)}
    rows = []
    for label, by_lat in data.items():
        for lat, m in by_lat.items():
            pp, av, mo = m["pick_place"], m["avoid"], m["modes"]
            rows.append((label, str(lat), pct(pp["successes"], n), pct(av["successes"], n),
                         f"{mo['switched']}/{mo['n']} ({mo['switched_wide']} wide)", f"{pp['jerk_boundary_rad_s3']:.0f}", f"{pp['jerk_interior_rad_s3']:.0f}"))
    png = figure_path(ws.figures_dir, "continuation_latency.png")
    plot(data, png)
    return StudyResult(
        name="continuation",
        tables=(Table(f"Lock-step, the same {n} episode seeds per task for every cell; latency = ticks between an "
                      f"observation and its chunk's arrival (30 Hz); switched = rollouts of {cfg.rollouts} from the one avoid "
                      "state that went to both sides (beyond ±3 cm; wide: beyond ±6 cm) before the pillar; jerk of the commanded joint targets on pick_place "
                      "[rad/s³] at chunk boundaries and inside chunks",
                      ("scheme", "latency", "pick_place", "avoid", "switched", "jerk boundary", "jerk interior"),
                      tuple(rows)),),
        figures=(Figure(str(png), "Success and boundary jerk against inference latency; DFMP solid, flow dashed."),),
        findings=tuple(findings(data)),
        notes=(f"DFMP: the ablation's `{DFMP_SETTING}` run with its sampling (one chunk per inference); dfmp prefix-trained: "
               f"its `{PREFIX_TRAINED_SETTING}` run, the same sampling; flow: the ablation's flow run. RTC here is the hard-mask inpainting of real-time chunking (the frozen steps put on their own "
               "path at every ODE step), without RTC's guidance term and soft mask.",
               "The chunk is asked for every T_a = 8 ticks, or sooner where the delay would let the plan run out "
               "(request_period_steps, as live): at 10 ticks every 3 ticks, so that each chunk lands as the previous one "
               "runs out: no two chunks cover a tick, and temporal ensembling is then the same as replace."),
        provenance=Provenance(cfg.command() + " --only continuation", f"training seed {cfg.seed}, evaluation master seed "
                              f"{cfg.seed + EVAL_SEED_OFFSET}", f"{n} evaluation episodes per task, scheme and latency; "
                              f"{cfg.rollouts} avoid rollouts each", ws.hardware, time.perf_counter() - t0),
        data={label: {str(k): v for k, v in by.items()} for label, by in data.items()},
    )


def findings(data: dict[str, dict[int, dict]]) -> list[str]:
    """DFMP's continuation (each prefix scheme) at :data:`TARGET_LATENCY` ticks against zero latency and against
    the other schemes."""
    out = []
    for key in [s.label for s in SCHEMES if s.switch == "prefix" and s.setting != "flow"]:
        if key not in data or not {0, TARGET_LATENCY} <= set(data[key]):
            continue
        d0, d6 = data[key][0], data[key][TARGET_LATENCY]
        rate = {t: (100 * d0[t]["successes"] / d0[t]["episodes"], 100 * d6[t]["successes"] / d6[t]["episodes"])
                for t in ablation.TASKS}
        out.append(f"{key} at {TARGET_LATENCY} ticks of latency against 0: "
                   + ", ".join(f"{t} {rate[t][1]:.0f} % vs {rate[t][0]:.0f} % ({rate[t][1] - rate[t][0]:+.0f} points)"
                               for t in ablation.TASKS) + ".")
    if not out:
        return []
    jerk = {label: by[TARGET_LATENCY]["pick_place"]["jerk_boundary_rad_s3"] for label, by in data.items()}
    order = sorted(jerk, key=jerk.get)
    out.append(f"Boundary jerk at {TARGET_LATENCY} ticks (pick_place, rad/s³), lowest first: "
               + ", ".join(f"{k} {jerk[k]:.0f}" for k in order) + ".")
    succ = {label: np.mean([by[TARGET_LATENCY][t]["successes"] / by[TARGET_LATENCY][t]["episodes"] for t in ablation.TASKS])
            for label, by in data.items()}
    best = max(succ, key=succ.get)
    out.append(f"Mean success over both tasks at {TARGET_LATENCY} ticks: best {best} ({100 * succ[best]:.0f} %); "
               + ", ".join(f"{k} {100 * v:.0f} %" for k, v in succ.items()) + ".")
    return out
