"""Study 4, the paper's Fig. 7: success against training step for DFMP and Diffusion Policy on ``pick_place``.

The points are the checkpoints of the success study (same runs, same evaluation episodes), so
this study costs nothing once that one has run. The x axis is the optimizer step; the training
wall time to reach it is in the table, because a DFMP step and a Diffusion step do not cost the same.
"""

from __future__ import annotations

import time

from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.result import Figure, Provenance, StudyResult, Table, figure_path, pct
from dfmp.bench.paper.study import study
from dfmp.bench.paper.success import curve
from dfmp.bench.paper.workspace import EVAL_SEED_OFFSET, Workspace

TASK = "pick_place"
POLICIES = ("dfmp", "diffusion")


def plot(curves: dict[str, list[dict]], path, title: str) -> None:
    """Success rate (with Wilson 95 % bars) against step, one line per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 3.8), dpi=120)
    for name, pts in curves.items():
        steps = [p["step"] for p in pts]
        rate = [p["successes"] / p["trials"] for p in pts]
        lo = [r - p["ci95"][0] for r, p in zip(rate, pts, strict=True)]
        hi = [p["ci95"][1] - r for r, p in zip(rate, pts, strict=True)]
        ax.errorbar(steps, rate, yerr=[lo, hi], marker="o", capsize=3, label=name)
    ax.set_xlabel("training step")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(title, fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


@study("convergence", section=4, priority=3, title="Convergence (paper Fig. 7)",
       claim="DFMP reaches high success in fewer training steps than Diffusion Policy.")
def run(cfg: PaperConfig, ws: Workspace) -> StudyResult:
    t0 = time.perf_counter()
    curves = {p: curve(ws, TASK, p) for p in POLICIES if p in cfg.policies}
    png = figure_path(ws.figures_dir, "convergence.png")
    plot(curves, png, f"{TASK}: success vs step ({cfg.trials} trials per point, preset {cfg.preset})")
    rows = []
    for i, step in enumerate(cfg.checkpoint_steps()):
        cells = [str(step)]
        for p in curves:
            pt = curves[p][i]
            cells += [pct(pt["successes"], pt["trials"]), f"{pt['train_s']:.0f}"]
        rows.append(cells)
    columns = ["step", *[c for p in curves for c in (f"{p} success", f"{p} train s")]]
    findings = []
    if len(curves) == 2:
        first = {p: next((pt["step"] for pt in pts if pt["successes"] == max(q["successes"] for q in pts)), None)
                 for p, pts in curves.items()}
        rate = {p: pts[-1]["successes"] / pts[-1]["trials"] for p, pts in curves.items()}
        cost = {p: pts[-1]["train_s"] / max(1, pts[-1]["step"]) for p, pts in curves.items()}
        best = ("neither succeeded at any checkpoint" if all(pt["successes"] == 0 for pts in curves.values() for pt in pts)
                else f"DFMP first reaches its best at step {first['dfmp']}, Diffusion at step {first['diffusion']}")
        findings.append(
            f"{TASK}: at the last step DFMP {100 * rate['dfmp']:.0f} % vs Diffusion {100 * rate['diffusion']:.0f} %; "
            f"{best}. One DFMP training step cost "
            f"{cost['dfmp'] / max(cost['diffusion'], 1e-9):.1f}x a Diffusion step here "
            f"({1e3 * cost['dfmp']:.0f} vs {1e3 * cost['diffusion']:.0f} ms).")
    return StudyResult(
        name="convergence",
        tables=(Table(f"{TASK}: success ({cfg.trials} trials) and cumulative training wall time [s] per checkpoint",
                      tuple(columns), tuple(rows)),),
        figures=(Figure(str(png), f"Success vs training step on {TASK}, DFMP and Diffusion Policy (Wilson 95 % bars)."),),
        findings=tuple(findings),
        provenance=Provenance(cfg.command(), f"training seed {cfg.seed}, evaluation master seed {cfg.seed + EVAL_SEED_OFFSET}",
                              f"{cfg.episodes} demonstrations; {cfg.trials} evaluation episodes per checkpoint",
                              ws.hardware, time.perf_counter() - t0),
        data={"curves": curves},
    )
