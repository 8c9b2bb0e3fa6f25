"""Study 3, the paper's Table 1: success of DFMP, Flow, Diffusion and IMLE on ``pick_place`` and ``avoid``.

Each policy is trained once per task (same data, preset, steps and seed) and every snapshot in
``cfg.checkpoint_steps()`` is evaluated lock-step on the same ``cfg.trials`` episode seeds.
Reported per cell: the best checkpoint and the mean of the last three (the paper's two columns).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.result import Provenance, StudyResult, Table, pct
from dfmp.bench.paper.study import study
from dfmp.bench.paper.workspace import EVAL_SEED_OFFSET, Workspace


def curve(ws: Workspace, task: str, policy: str) -> list[dict[str, Any]]:
    """Evaluations of every checkpoint of ``policy`` on ``task``: [{step, successes, trials, ci95, train_s}, ...]."""
    run = ws.train(task, policy)
    out, elapsed = [], 0.0
    for ck, wall in zip(run.checkpoints, run.slice_wall_s, strict=True):
        ev = ws.evaluate(ck, task)
        elapsed += wall
        out.append({"step": ck.step, "successes": ev["successes"], "trials": ev["episodes"], "ci95": ev["ci95"],
                    "train_s": elapsed, "inference_ms_p50": ev["inference_ms_p50"], "modes": ev["modes"]})
    return out


def summarize(points: list[dict[str, Any]]) -> dict[str, float]:
    """Best and mean-of-last-3 success rate of a checkpoint curve."""
    rates = [p["successes"] / p["trials"] for p in points]
    return {"best": max(rates), "last3": float(np.mean(rates[-3:])), "n_last": len(rates[-3:])}


@study("success", section=3, priority=2, title="Success (paper Table 1)",
       claim="DFMP matches or beats Diffusion Policy, continuous Flow Matching and IMLE in success rate.")
def run(cfg: PaperConfig, ws: Workspace) -> StudyResult:
    import time

    t0 = time.perf_counter()
    curves = {task: {p: curve(ws, task, p) for p in cfg.policies} for task in cfg.tasks}
    stats = {task: {p: summarize(c) for p, c in by.items()} for task, by in curves.items()}
    n = cfg.trials
    columns = ["policy"] + [f"{t} {k}" for t in cfg.tasks for k in ("best", "mean last 3")]
    rows = []
    for p in cfg.policies:
        cells = []
        for t in cfg.tasks:
            pts = curves[t][p]
            best = max(pts, key=lambda x: x["successes"])
            cells += [pct(best["successes"], n) + f" @{best['step']}", f"{100 * stats[t][p]['last3']:.0f} %"]
        rows.append([p, *cells])
    detail = [[t, p, str(pt["step"]), pct(pt["successes"], pt["trials"]), f"{pt['ci95'][0]:.2f}–{pt['ci95'][1]:.2f}",
               f"{pt['train_s']:.0f}", f"{pt['inference_ms_p50']:.1f}"]
              for t in cfg.tasks for p in cfg.policies for pt in curves[t][p]]
    findings = []
    for t in cfg.tasks:
        d = stats[t]["dfmp"]["last3"]
        others = {p: stats[t][p]["last3"] for p in cfg.policies if p != "dfmp"}
        best_other = max(others, key=others.get)
        verdict = "beats" if d > others[best_other] else "ties" if d == others[best_other] else "trails"
        if all(stats[t][p]["best"] == 0 for p in cfg.policies):
            findings.append(f"{t}: no policy succeeded in any evaluated checkpoint ({cfg.steps} steps, preset {cfg.preset}): "
                            "this run cannot rank the policies on success.")
            continue
        findings.append(f"{t}: DFMP {verdict} the best baseline ({best_other}) on mean-of-last-3 success: "
                        f"{100 * d:.0f} % vs {100 * others[best_other]:.0f} % ({n} trials per checkpoint).")
    steps = cfg.checkpoint_steps()
    return StudyResult(
        name="success",
        tables=(Table(f"Success over {n} trials per checkpoint; best checkpoint (@ step) and mean of the last "
                      f"{min(3, len(steps))} checkpoints (steps {steps[-3:]})", tuple(columns), tuple(rows)),
                Table("Every evaluated checkpoint (Wilson 95 % interval, cumulative training wall time, "
                      "median chunk inference in the evaluation)",
                      ("task", "policy", "step", "success", "95 % CI", "train s", "inference ms"), tuple(detail))),
        findings=tuple(findings),
        notes=("DFMP draws one chunk per inference here, as every baseline does, and as `make demo` does since "
               "2026-12-23 (it trains the same DFMP settings for 3000 steps; until then it averaged 8 of 16 chunks "
               "drawn per inference, test-time compute no baseline gets in this table); its success is in the README.",),
        provenance=Provenance(cfg.command(), f"collection seeds {cfg.seed}..{cfg.seed + cfg.episodes - 1}, training seed "
                              f"{cfg.seed}, evaluation master seed {cfg.seed + EVAL_SEED_OFFSET}",
                              f"{cfg.episodes} demonstrations per task; {n} evaluation episodes per checkpoint",
                              ws.hardware, time.perf_counter() - t0),
        data={"curves": curves, "stats": stats},
    )
