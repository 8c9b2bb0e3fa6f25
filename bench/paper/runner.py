"""Run the studies of a profile and keep ``BENCHMARKS.md`` up to date after each one.

    results = run_paper(get_profile("quick"), Path("BENCHMARKS.md"), Path("docs/bench"))

Before the studies, :func:`prefetch` trains every run the studies will ask for (and evaluates its
checkpoints) in ``cfg.workers`` processes, longest jobs first; the studies then read the cache.

Each finished :class:`StudyResult` is stored as ``<cache>/studies/result-<name>.json``; the
Markdown is rewritten from every stored result of the profile after each study, so ``--only``
refreshes one section and keeps the others, and a run that is cut short leaves what it finished.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from bench.paper.config import PaperConfig
from bench.paper.report import write_markdown
from bench.paper.result import StudyResult
from bench.paper.study import StudySpec, select, studies_in_section_order
from bench.paper.workspace import Workspace

COST_RANK = {"dfmp": 0, "imle": 1, "diffusion": 2, "flow": 3}
"""Longest training per step first (measured on this CPU: DFMP and IMLE cost ~5-10x a Flow step)."""


@dataclass(frozen=True)
class Job:
    """One training run and the evaluations of its checkpoints (all, or only the final one)."""

    task: str
    policy: str
    tokenizer: str | None = None
    vocab: int | None = None
    eval_all: bool = True


def training_jobs(cfg: PaperConfig) -> list[Job]:
    """Every run the studies use: each policy on each task (all checkpoints evaluated: success,
    convergence; the avoid runs also serve multimodality) and the tokenizer ablation's DFMP runs
    (final checkpoint), without duplicates, longest first."""
    jobs = [Job(t, p) for t in cfg.tasks for p in cfg.policies]
    for tok in cfg.token_success:
        for v in cfg.token_vocabs:
            main = tok == "bin" and v == cfg.vocab and cfg.token_task in cfg.tasks
            if not main:
                jobs.append(Job(cfg.token_task, "dfmp", tok, v, eval_all=False))
    return sorted(jobs, key=lambda j: (COST_RANK[j.policy], j.task))


def run_job(cfg: PaperConfig, job: Job) -> str:
    """Train ``job``'s run and evaluate its checkpoints (in this process; all results land in the cache)."""
    ws = Workspace(cfg, cfg.cache / "figures")
    run = ws.train(job.task, job.policy, job.tokenizer, job.vocab)
    for ck in run.checkpoints if job.eval_all else run.checkpoints[-1:]:
        ws.evaluate(ck, job.task)
    return run.label


def prefetch(cfg: PaperConfig, log: Callable[[str], None], names: list[str] | None = None) -> None:
    """Collect the datasets here, then run :func:`training_jobs` in ``cfg.workers`` spawned processes."""
    needs_runs = {"tokenizers", "multimodality", "success", "convergence"}
    if names is not None and not needs_runs & set(names):
        return
    ws = Workspace(cfg, cfg.cache / "figures", log)
    for task in sorted({*cfg.tasks, cfg.token_task}):
        ws.dataset(task)
    jobs = training_jobs(cfg)
    if cfg.workers <= 1:
        for j in jobs:
            run_job(cfg, j)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    log(f"training and evaluating {len(jobs)} runs in {cfg.workers} processes")
    with ProcessPoolExecutor(cfg.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(run_job, cfg, j): j for j in jobs}
        for i, f in enumerate(as_completed(futures), 1):
            log(f"run {i}/{len(jobs)} done: {f.result()} on {futures[f].task}")


def _result_path(cfg: PaperConfig, name: str) -> Path:
    return cfg.cache / "studies" / f"result-{name}.json"


def stored_results(cfg: PaperConfig) -> dict[str, StudyResult]:
    """Every study result stored for this profile, by name."""
    out = {}
    for spec in studies_in_section_order():
        p = _result_path(cfg, spec.name)
        if p.exists():
            out[spec.name] = StudyResult.from_json(json.loads(p.read_text()))
    return out


def run_paper(
    cfg: PaperConfig,
    md_path: Path,
    figures_dir: Path,
    only: list[str] | None = None,
    log: Callable[[str], None] | None = None,
    on_study: Callable[[StudySpec, int, int], None] | None = None,
) -> dict[str, StudyResult]:
    """Run the chosen studies (all by default) in priority order; returns every stored result.

    ``on_study(spec, i, n)`` is called before study i of n starts (and with i = n at the end).
    """
    specs = select(only)
    ws = Workspace(cfg, figures_dir, log)
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    t0 = time.perf_counter()
    prefetch(cfg, ws.log, only)
    for i, spec in enumerate(specs):
        if on_study is not None:
            on_study(spec, i, len(specs))
        res = dataclasses.replace(spec.run(cfg, ws), name=spec.name, title=spec.title, claim=spec.claim)
        path = _result_path(cfg, spec.name)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res.to_json(), indent=1))
        write_markdown(cfg, studies_in_section_order(), stored_results(cfg), md_path, time.perf_counter() - t0, started)
    if on_study is not None:
        on_study(specs[-1], len(specs), len(specs))
    return stored_results(cfg)
