"""The Markdown writer: a list of :class:`StudyResult` → ``BENCHMARKS.md``.

Layout: title, a banner naming the profile (a ``tiny`` run says its numbers are not evidence),
the run's sizes and provenance, the reading (every study's findings, then why), then one section
per study in the issue's order with its claim, tables, figures (paths relative to the Markdown
file), notes and a provenance line. A study that has not run yet shows as such, so the file can
be written after every study.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.multimodality import DFMP_T1
from dfmp.bench.paper.result import StudyResult, Table
from dfmp.bench.paper.study import StudySpec

BANNERS = {
    "tiny": "**TINY run — a pipeline check, not evidence.** {steps} training steps, {trials} evaluation episode(s) of "
            "{ticks} ticks, {rollouts} rollouts: every table below is filled from a real run, but no number in it says anything about the "
            "policies. Run `dfmp bench paper --quick` (≈ 1 h on 2 CPU cores) or `dfmp bench paper` (GPU) for results.",
    "quick": "**QUICK run — small networks, short training, few trials (2 CPU cores).** The paper trains the "
             "[256, 512, 1024] U-Net for far longer and evaluates 50 trials; here the networks are the `{preset}` "
             "preset, {steps} optimizer steps, {trials} trials per checkpoint and {rollouts} rollouts. Read the "
             "ratios and the trends, not the absolute success rates.",
    "rank": "**RANK run — small networks, 50 episodes per figure (2 CPU cores).** The `{preset}` preset and {steps} "
            "optimizer steps as in the quick profile, but {trials} evaluation episodes per figure and {rollouts} rollouts, "
            "so that Wilson intervals can separate policies; baselines trained for DFMP's training wall time.",
    "full": "**FULL run** — the paper's network ({preset} preset), {steps} steps, {trials} trials, {rollouts} rollouts.",
}


def _table(t: Table) -> str:
    head = "| " + " | ".join(t.columns) + " |\n|" + "|".join("---" for _ in t.columns) + "|\n"
    body = "".join("| " + " | ".join(c.replace("|", "\\|") for c in r) + " |\n" for r in t.rows)
    return f"*{t.caption}*\n\n{head}{body}"


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5).stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def _dfmp_loss(cfg: PaperConfig) -> str:
    keys = dict(cfg.dfmp)
    if keys.get("loss", "kl") == "ce":
        smooth = f" against labels smoothed over σ = {keys['label_sigma']:g} bins" if keys.get("label_sigma") else ""
        return f"the cross-entropy per token{smooth}"
    return "the generalized-KL loss per token"


def _why(cfg: PaperConfig, results: dict[str, StudyResult]) -> list[str]:
    """Mechanisms behind the findings, stated only where the numbers they explain exist."""
    out = []
    speed = results.get("speed")
    if speed is not None:
        cpu = speed.data["latency_ms"]["cpu"]
        flow_cmp = (f"Against Flow Matching, which also takes 10 steps, DFMP takes {cpu['dfmp'] / cpu['flow']:.1f}x the time: "
                    "on the same T_p positions its U-Net reads an embedding per token and writes V logits for each of the "
                    "D_a tokens of a step (D_a·V output channels, not D_a), and every step draws from them."
                    if cpu["dfmp"] > cpu["flow"] else
                    f"Against Flow Matching, which also takes 10 steps, DFMP is not slower ({cpu['dfmp'] / cpu['flow']:.2f}x).")
        out.append(f"DFMP's speed advantage over Diffusion Policy ({cpu['diffusion'] / cpu['dfmp']:.0f}x here) is the step "
                   f"count: 10 CTMC Euler steps against 100 DDPM steps on the same U-Net. {flow_cmp} IMLE's single pass is "
                   "the cheapest of all.")
    conv = results.get("convergence")
    if conv is not None and "dfmp" in conv.data["curves"] and "diffusion" in conv.data["curves"]:
        c = conv.data["curves"]
        r = (c["dfmp"][-1]["train_s"] / max(1, c["dfmp"][-1]["step"])) / max(1e-9, c["diffusion"][-1]["train_s"] / max(1, c["diffusion"][-1]["step"]))
        out.append(f"A DFMP training step cost {r:.1f}x a Diffusion step on this CPU (an embedding per token in, a V-way "
                   f"softmax and {_dfmp_loss(cfg)} out), so at equal wall time DFMP has seen fewer batches.")
    mm = results.get("multimodality")
    if mm is not None and "side_entropy" in mm.data:
        se = mm.data["side_entropy"]
        others = {k: v for k, v in se.items() if k not in ("dfmp", "expert", *mm.data.get("variants", ()))}
        if others:
            best = max(others, key=others.get)
            rel = "more evenly than" if se["dfmp"] > others[best] else "no more evenly than"
            temp = dict(cfg.dfmp).get("temperature", 1.0)
            line = (f"Mode coverage: DFMP split its rollouts between the two sides {rel} the best baseline "
                    f"({best}: {others[best]:.2f} vs DFMP {se['dfmp']:.2f} bit, expert {se.get('expert', 0):.2f}). DFMP "
                    "samples each token from a categorical, so both sides stay reachable as long as the network keeps "
                    "both in its logits")
            if temp < 1.0:
                line += (f"; but it samples at temperature {temp:g} (the demo's setting, chosen for success), which "
                         "sharpens every token's distribution towards its most likely value and so towards the side the "
                         "network favours from this state")
                if DFMP_T1 in se:
                    sides, counts = mm.data["sides"][DFMP_T1], mm.data["counts"][DFMP_T1]
                    line += (f". The same checkpoint at temperature 1 split {se[DFMP_T1]:.2f} bit "
                             f"({sides.get('left', 0)}L/{sides.get('right', 0)}R), succeeding "
                             f"{counts.get('left', 0) + counts.get('right', 0)} times: temperature trades coverage "
                             "against precision")
            out.append(line + ".")
    if mm is not None and "switched" in mm.data:
        sw, n = mm.data["switched"], sum(mm.data["counts"].get("expert", {}).values()) or 1
        variants = set(mm.data.get("variants", ()))
        failed = {k: c.get("failed", 0) for k, c in mm.data["counts"].items()}
        policies = {k: v for k, v in sw.items() if k != "expert" and k not in variants}
        line = ("Temporal consistency: rollouts that went to both sides of the pillar before reaching it (a new mode "
                "drawn in a later chunk) — " + ", ".join(f"{k} {v}/{n}" for k, v in policies.items())
                + ". DFMP's prefix inpainting (`ChunkScheduler.prefix_for`) clamps only the rows up to the time the new "
                "chunk takes over: with the simulated latency of 0 ticks of lock-step evaluation that is T_o = 2 of "
                "T_p = 16 rows, so DFMP may redraw the side at every chunk as the baselines do")
        if max(policies.values(), default=0) <= 0.1 * n:
            line += ("; here every policy committed to a side in its first chunks in at least 90 % of the rollouts, so "
                     "this test does not separate them")
        elif sw.get("dfmp", 0) * 2 >= failed.get("dfmp", 0) > 0:
            line += "; switching sweeps the arm across the pillar, which is how most of DFMP's failed rollouts fail"
        if DFMP_T1 in sw:
            line += (f". At temperature 1 the same DFMP checkpoint switched in {sw[DFMP_T1]}/{n} rollouts and failed "
                     f"{failed.get(DFMP_T1, 0)}/{n}: what keeps this DFMP on one side is the low temperature, not the "
                     "two-row prefix")
        out.append(line + ".")
    succ = results.get("success")
    if succ is not None:
        stats = succ.data["stats"]
        if all(v["best"] == 0 for by in stats.values() for v in by.values()):
            out.append("No policy succeeded at this training budget, so this run neither supports nor contradicts the "
                       "paper's success claim; that needs the full profile (the paper's network, 20k+ steps).")
        else:
            from dfmp.deploy.eval import wilson_interval

            curves = succ.data["curves"]
            for task, by in curves.items():
                pooled = {p: (sum(pt["successes"] for pt in c[-3:]), sum(pt["trials"] for pt in c[-3:])) for p, c in by.items()}
                best = max((p for p in pooled if p != "dfmp"), key=lambda p: pooled[p][0] / pooled[p][1])
                lo_d, hi_d = wilson_interval(*pooled["dfmp"])
                lo_b, hi_b = wilson_interval(*pooled[best])
                apart = hi_d < lo_b or hi_b < lo_d
                cost = ", ".join(f"{p} {c[-1]['train_s']:.0f} s" for p, c in by.items())
                out.append(f"{task}: pooled over the last 3 checkpoints (same episode seeds), DFMP {pooled['dfmp'][0]}/"
                           f"{pooled['dfmp'][1]} (95 % CI {lo_d:.2f}–{hi_d:.2f}) against {best} {pooled[best][0]}/"
                           f"{pooled[best][1]} ({lo_b:.2f}–{hi_b:.2f}): "
                           + ("the intervals do not overlap." if apart else "the intervals overlap, so this run does not "
                              "rank the two.")
                           + f" Equal optimizer steps are not equal compute: training wall time to the last checkpoint "
                           f"was {cost}.")
    return out


def render(cfg: PaperConfig, specs: list[StudySpec], results: dict[str, StudyResult], md_path: Path,
           total_wall_s: float, started: str, origin: dict[str, str] | None = None) -> str:
    """The whole Markdown document (see the module docstring). ``origin``: the profile each result came from
    (a section from another profile's cache says so)."""
    origin = origin or {}
    borrowed = [s for s in specs if origin.get(s.name, cfg.profile) != cfg.profile]
    own = {k: r for k, r in results.items() if origin.get(k, cfg.profile) == cfg.profile}
    from dfmp.train.presets import get_preset

    preset = get_preset(cfg.preset)
    banner = BANNERS[cfg.profile].format(preset=cfg.preset, steps=cfg.steps, trials=cfg.trials, rollouts=cfg.rollouts,
                                         ticks=cfg.eval_max_steps or "the task's")
    done = [s for s in specs if s.name in results]
    hw = next((r.provenance.hardware for r in results.values() if r.provenance), "?")
    lines = [
        "# BENCHMARKS — dfmp against the seed paper's claims",
        "",
        f"> {banner}",
        "",
        f"Produced by `{cfg.command()}` (cache `{cfg.cache}`), commit `{_git_commit()}`, written {started}; computing the "
        f"{len(done) - len(borrowed)}/{len(specs)} studies of this profile took "
        f"{sum(r.provenance.wall_s for r in own.values() if r.provenance) / 60:.1f} "
        f"min of wall time (this invocation: {total_wall_s / 60:.1f} min, the rest from the cache).",
        *([f"Sections {', '.join(f'{s.section} ({s.name})' for s in borrowed)} come from other profiles' caches under "
           f"`{cfg.root}`, each named in its section with the command that produced it."] if borrowed else []),
        f"Hardware: {hw}.",
        "",
        f"Sizes: robot `{cfg.robot}` (sim, lock-step, state observations — no cameras, except the camera row of section 7), training preset `{cfg.preset}` "
        f"(U-Net {list(preset.down_dims)}, T_o={preset.T_o}, T_p={preset.T_p}, T_a={preset.T_a}), {cfg.steps} steps, "
        f"batch {cfg.batch_size or preset.batch_size}, {cfg.episodes} scripted demonstrations per task, checkpoints at steps "
        f"{cfg.checkpoint_steps()}, {cfg.trials} evaluation episodes per checkpoint"
        f"{f' of at most {cfg.eval_max_steps} ticks' if cfg.eval_max_steps else ''}, {cfg.rollouts} multimodality rollouts, "
        f"DFMP bin tokenizer V={cfg.vocab} with {', '.join(f'{k} {v}' for k, v in cfg.dfmp)} (the demo's settings; "
        f"one chunk per inference, as the baselines draw). Regenerate with `{cfg.command()}` (cached runs are reused).",
        "",
        "## Reading",
        "",
        "What the numbers below say (computed from them):",
        "",
    ]
    for s in specs:
        if s.name in results:
            lines += [f"- **{s.title}** — {f}" for f in results[s.name].findings]
    why = _why(cfg, own)
    if why:
        lines += ["", "Why:", ""] + [f"- {w}" for w in why]
    lines.append("")
    for s in specs:
        lines += [f"## {s.section}. {s.title}", "", f"*Paper's claim:* {s.claim}", ""]
        r = results.get(s.name)
        if r is not None and s in borrowed:
            lines += [f"*From the `{origin[s.name]}` profile ({BANNERS[origin[s.name]].split('—')[0].strip('* ')}).*", ""]
        if r is None:
            lines += ["_Not run yet in this profile (run the command above; `--only " + s.name + "` runs just this study)._", ""]
            continue
        for t in r.tables:
            lines += [_table(t)]
        for f in r.figures:
            rel = os.path.relpath(Path(f.path).resolve(), Path(md_path).resolve().parent)
            lines += [f"![{f.caption}]({rel})", "", f"*{f.caption}*", ""]
        if r.findings:
            lines += [f"**Finding:** {f}" for f in r.findings] + [""]
        if r.notes:
            lines += ["Notes:", ""] + [f"- {n}" for n in r.notes] + [""]
        p = r.provenance
        if p is not None:
            lines += [f"<sub>Produced by `{p.command}` · seeds: {p.seeds} · episodes: {p.episodes} · hardware: {p.hardware} · "
                      f"{p.wall_s:.0f} s wall (cached parts cost ~0).</sub>", ""]
    return "\n".join(lines)


def write_markdown(cfg: PaperConfig, specs: list[StudySpec], results: dict[str, StudyResult], md_path: Path,
                   total_wall_s: float, started: str | None = None, origin: dict[str, str] | None = None) -> Path:
    """Write :func:`render`'s document to ``md_path`` (atomically) and return the path."""
    md_path = Path(md_path)
    md_path.parent.mkdir(parents=True, exist_ok=True)
    text = render(cfg, specs, results, md_path, total_wall_s, started or time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                  origin)
    tmp = md_path.with_name(md_path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, md_path)
    return md_path
