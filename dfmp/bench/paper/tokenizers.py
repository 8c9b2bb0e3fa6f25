"""Study 1, the paper's Fig. 6: which action tokenizer, at which vocabulary size?

(a) Reconstruction MSE (normalized action units, [-1, 1] per dimension) of all eight tokenizers
    against vocabulary size V, on the collected ``pick_place`` action chunks (T_p steps each),
    with ``dfmp.train.tokenizers.compare``. Combinations a tokenizer cannot represent are marked "—".
(b) Success of DFMP with Bin, Quantile and KD-Tree tokens at two vocabulary sizes on
    ``cfg.token_task`` (final checkpoint, ``cfg.trials`` episodes, the success study's seeds).
"""

from __future__ import annotations

import time

from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.result import Figure, Provenance, StudyResult, Table, figure_path, pct
from dfmp.bench.paper.study import study
from dfmp.bench.paper.workspace import EVAL_SEED_OFFSET, Workspace, torch_threads

RECON_TASK = "pick_place"


def reconstruction(cfg: PaperConfig, ws: Workspace) -> dict:
    """``{"mse": {name: {V: mse | None}}, "skipped": ..., "chunks": N, "horizon": T_p}`` (cached)."""
    from dfmp.train.presets import get_preset
    from dfmp.train.tokenizers.base import TOKENIZERS, available_tokenizers
    from dfmp.train.tokenizers.compare import action_chunks, compare_tokenizers
    from dfmp.train.tokenizers.vq import VQTokenizer

    horizon = get_preset(cfg.preset).T_p
    dataset = ws.dataset(RECON_TASK)

    def compute() -> dict:
        chunks = action_chunks(dataset, horizon=horizon, max_chunks=cfg.recon_chunks, seed=cfg.seed)
        names = available_tokenizers()
        options = {n: {"steps": cfg.vq_steps, "seed": cfg.seed} if issubclass(TOKENIZERS[n], VQTokenizer) else {"seed": cfg.seed}
                   for n in names}
        ws.log(f"tokenizers: fitting {len(names)} tokenizers x V={list(cfg.recon_vocabs)} on {len(chunks)} chunks")
        with torch_threads(cfg.threads):
            comp = compare_tokenizers(chunks, cfg.recon_vocabs, names, options)
        return {"mse": comp.mse, "skipped": comp.skipped, "chunks": int(len(chunks)), "horizon": horizon}

    return ws.cached(f"tokenizer-recon-{'-'.join(map(str, cfg.recon_vocabs))}-c{cfg.recon_chunks}-vq{cfg.vq_steps}", compute)


def plot_success(rates: dict[str, dict[int, float]], path, title: str) -> None:
    """Grouped bars of success per tokenizer at each vocabulary size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(rates)
    vocabs = sorted({v for r in rates.values() for v in r})
    x = np.arange(len(names))
    width = 0.8 / len(vocabs)
    fig, ax = plt.subplots(figsize=(5.5, 3.4), dpi=120)
    for j, v in enumerate(vocabs):
        ax.bar(x + (j - (len(vocabs) - 1) / 2) * width, [rates[n].get(v, 0.0) for n in names], width, label=f"V={v}")
    ax.set_xticks(x, names)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.set_title(title, fontsize=9)
    ax.legend()
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


@study("tokenizers", section=1, priority=5, title="Tokenizers (paper Fig. 6)",
       claim="Simple per-dimension tokenizers (Bin, Quantile) reconstruct and perform as well as learned VQ codebooks; "
             "a moderate vocabulary is enough.")
def run(cfg: PaperConfig, ws: Workspace) -> StudyResult:
    from dfmp.train.tokenizers.compare import plot_comparison

    t0 = time.perf_counter()
    rec = reconstruction(cfg, ws)
    vocabs = [str(v) for v in cfg.recon_vocabs]
    recon_png = figure_path(ws.figures_dir, "tokenizers_reconstruction.png")
    plot_comparison(rec["mse"], recon_png, title=f"{RECON_TASK} actions: {rec['chunks']} chunks of T_p={rec['horizon']}")
    recon_rows = [(name, *("—" if by[v] is None else f"{by[v]:.2e}" for v in vocabs)) for name, by in rec["mse"].items()]

    task, n = cfg.token_task, cfg.trials
    success: dict[str, dict[int, dict]] = {}
    for tok in cfg.token_success:
        success[tok] = {}
        for v in cfg.token_vocabs:
            ck = ws.train(task, "dfmp", tokenizer=tok, vocab=v).final
            success[tok][v] = ws.evaluate(ck, task)
    rates = {t: {v: e["successes"] / e["episodes"] for v, e in by.items()} for t, by in success.items()}
    succ_png = figure_path(ws.figures_dir, "tokenizers_success.png")
    plot_success(rates, succ_png, f"DFMP on {task}: success by tokenizer ({n} trials, step {cfg.steps})")
    succ_rows = [(t, *(pct(success[t][v]["successes"], success[t][v]["episodes"]) for v in cfg.token_vocabs),
                  *(f"{rec['mse'].get(t, {}).get(str(v)):.2e}" if rec["mse"].get(t, {}).get(str(v)) is not None else "—"
                    for v in cfg.token_vocabs))
                 for t in cfg.token_success]

    finite = {(name, int(v)): e for name, by in rec["mse"].items() for v, e in by.items() if e is not None}
    largest = str(max(cfg.recon_vocabs))
    at_max = {name: by[largest] for name, by in rec["mse"].items() if by.get(largest) is not None}
    best = min(at_max, key=at_max.get) if at_max else None
    findings = []
    if best is not None:
        findings.append(f"Reconstruction at V={largest}: lowest MSE {best} ({at_max[best]:.1e}); "
                        + ", ".join(f"{k} {e:.1e}" for k, e in sorted(at_max.items(), key=lambda kv: kv[1])) + ".")
    top = max(((t, v) for t in rates for v in rates[t]), key=lambda tv: rates[tv[0]][tv[1]])
    lead = (f"best {top[0]} V={top[1]} ({100 * rates[top[0]][top[1]]:.0f} %)" if rates[top[0]][top[1]] > 0
            else "no tokenizer succeeded at this budget")
    findings.append(f"DFMP success on {task} by tokenizer: {lead}; "
                    + "; ".join(f"{t} " + " / ".join(f"{100 * rates[t][v]:.0f} %" for v in cfg.token_vocabs)
                                for t in rates) + f" at V = {' / '.join(map(str, cfg.token_vocabs))}.")
    skipped = [f"{name} V={v}: {why}" for name, by in rec["skipped"].items() for v, why in by.items()]
    return StudyResult(
        name="tokenizers",
        tables=(Table(f"Reconstruction MSE (normalized units) on {rec['chunks']} {RECON_TASK} chunks of T_p={rec['horizon']}",
                      ("tokenizer", *(f"V={v}" for v in vocabs)), tuple(recon_rows)),
                Table(f"DFMP success on {task} by tokenizer ({n} trials, final checkpoint at step {cfg.steps}) "
                      f"and that tokenizer's reconstruction MSE on the {RECON_TASK} chunks of the table above",
                      ("tokenizer", *(f"success V={v}" for v in cfg.token_vocabs), *(f"MSE V={v} ({RECON_TASK})" for v in cfg.token_vocabs)),
                      tuple(succ_rows))),
        figures=(Figure(str(recon_png), "Reconstruction MSE against vocabulary size, all eight tokenizers."),
                 Figure(str(succ_png), f"DFMP success by tokenizer and vocabulary on {task}.")),
        findings=tuple(findings),
        notes=tuple(f"not representable: {s}" for s in skipped[:8]) + (
            f"VQ tokenizers fitted with {cfg.vq_steps} Adam steps.",),
        provenance=Provenance(cfg.command(), f"chunk subset and VQ seed {cfg.seed}; training seed {cfg.seed}; evaluation "
                              f"master seed {cfg.seed + EVAL_SEED_OFFSET}",
                              f"{cfg.episodes} demonstrations per task; {n} evaluation episodes per tokenizer",
                              ws.hardware, time.perf_counter() - t0),
        data={"mse": rec["mse"], "success": rates, "points": len(finite)},
    )
