"""Run the studies of a profile and keep ``BENCHMARKS.md`` up to date after each one.

    results = run_paper(get_profile("quick"), Path("BENCHMARKS.md"), Path("docs/bench"))

Before a study that reads trained runs, :func:`prefetch` trains those runs (and evaluates their
checkpoints) in ``cfg.workers`` processes, longest jobs first; the study then reads the cache.
Studies run cheap-first (:func:`dfmp.bench.paper.study.select`), so a run cut short keeps those.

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

from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.report import write_markdown
from dfmp.bench.paper.result import StudyResult
from dfmp.bench.paper.study import StudySpec, select, studies_in_section_order
from dfmp.bench.paper.workspace import Workspace

ROLLOUT_TASK = "avoid"
COST_RANK = {"dfmp": 0, "imle": 1, "diffusion": 2, "flow": 3}
"""Longest training per step first (measured on this CPU: DFMP and IMLE cost ~5-10x a Flow step); a
policy not measured yet goes last."""


@dataclass(frozen=True)
class Job:
    """One training run and the evaluations of its checkpoints (all, or only the final one)."""

    task: str
    policy: str
    tokenizer: str | None = None
    vocab: int | None = None
    eval_all: bool = True
    ablation: tuple[str, ...] = ()
    """Labels of :data:`dfmp.bench.paper.ablation.SETTINGS` that share this run: measured as that study does."""
    continuation: tuple[str, int] | None = None
    """(scheme, latency ticks) of the ``continuation`` study: that cell is measured (its runs trained first)."""


MAIN_RUN_STUDIES = ("success", "convergence", "multimodality")
"""Studies that read the main runs (each policy on each task, every checkpoint evaluated)."""


def training_jobs(cfg: PaperConfig, study_name: str) -> list[Job]:
    """The runs ``study_name`` reads, longest first: the main runs for :data:`MAIN_RUN_STUDIES`
    (the avoid runs also feed multimodality), the tokenizer ablation's DFMP runs (final checkpoint
    evaluated; the one equal to a main run is not repeated) for ``tokenizers``, none otherwise."""
    if study_name in MAIN_RUN_STUDIES:
        jobs = [Job(t, p) for t in cfg.tasks for p in cfg.policies]
    elif study_name == "ablation":
        from dfmp.bench.paper.ablation import groups

        jobs = [Job(t, g[0].policy, ablation=tuple(s.label for s in g)) for t in cfg.tasks for g in groups(cfg)]
    elif study_name == "continuation":
        from dfmp.bench.paper.ablation import groups
        from dfmp.bench.paper.continuation import LATENCIES, schemes

        # the runs first (one job per run and task, measuring only the rows the schemes read), then the cells,
        # longest delay first
        need = {s.setting for s in schemes(cfg)}
        jobs = [Job(t, g[0].policy, ablation=tuple(s.label for s in g if s.label in need)) for t in cfg.tasks
                for g in groups(cfg) if need & {s.label for s in g}]
        cells = [Job("avoid", "dfmp" if s.setting != "flow" else "flow", continuation=(s.label, lat))
                 for lat in sorted(LATENCIES, reverse=True) for s in schemes(cfg)]
        return jobs + cells
    elif study_name == "tokenizers":
        jobs = [Job(cfg.token_task, "dfmp", tok, v, eval_all=False) for tok in cfg.token_success for v in cfg.token_vocabs
                if not (tok == "bin" and v == cfg.vocab and cfg.token_task in cfg.tasks)]
    else:
        jobs = []
    return sorted(jobs, key=lambda j: (COST_RANK.get(j.policy, len(COST_RANK)), j.policy, j.task, j.ablation))


def run_job(cfg: PaperConfig, job: Job) -> str:
    """Train ``job``'s run and evaluate its checkpoints (in this process; all results land in the cache)."""
    ws = Workspace(cfg, cfg.cache / "figures")
    if job.continuation is not None:
        from dfmp.bench.paper.continuation import measure as measure_cell

        measure_cell(cfg, ws, *job.continuation)
        return f"{job.continuation[0]} at {job.continuation[1]} ticks"
    if job.ablation:
        from dfmp.bench.paper.ablation import SETTINGS, measure

        return measure(cfg, ws, job.task, tuple(s for s in SETTINGS if s.label in job.ablation))
    run = ws.train(job.task, job.policy, job.tokenizer, job.vocab)
    for ck in run.checkpoints if job.eval_all else run.checkpoints[-1:]:
        ws.evaluate(ck, job.task)
    return run.label


def prefetch(cfg: PaperConfig, jobs: list[Job], rollouts: bool, log: Callable[[str], None]) -> None:
    """Collect the datasets here, then run ``jobs`` (and, with ``rollouts``, the multimodality rollouts of
    the expert and of each avoid run once it is trained) in ``cfg.workers`` spawned processes."""
    if not jobs:
        return
    cells = [j for j in jobs if j.continuation is not None]
    if cells and len(cells) < len(jobs):  # the cells read trained runs: train (and measure) those first
        prefetch(cfg, [j for j in jobs if j.continuation is None], rollouts, log)
        jobs, rollouts = cells, False
    ws = Workspace(cfg, cfg.cache / "figures", log)
    for task in sorted({j.task for j in jobs}):
        ws.dataset(task)
    if cfg.workers <= 1:
        for j in jobs:
            run_job(cfg, j)
        return
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    log(f"training and evaluating {len(jobs)} runs in {cfg.workers} processes"
        + (" (multimodality rollouts start as each avoid run finishes)" if rollouts else ""))
    with ProcessPoolExecutor(cfg.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        pending = {pool.submit(run_job, cfg, j): j for j in jobs}
        if rollouts:
            pending[pool.submit(run_rollouts, cfg, "expert")] = None
        done_runs = 0
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                job = pending.pop(f)
                label = f.result()
                if job is None:
                    continue
                done_runs += 1
                log(f"run {done_runs}/{len(jobs)} done: {label} on {job.task}")
                if rollouts and job.task == ROLLOUT_TASK and job.tokenizer is None:
                    pending[pool.submit(run_rollouts, cfg, job.policy)] = None


def run_rollouts(cfg: PaperConfig, name: str) -> str:
    """The multimodality rollouts of ``name`` (in this process; cached)."""
    from dfmp.bench.paper.multimodality import actor_rollouts

    actor_rollouts(cfg, Workspace(cfg, cfg.cache / "figures"), name)
    return name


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


MERGE_ORDER = ("rank", "quick", "full")
"""Where :func:`merged_results` looks for a study this profile has not run (``tiny`` never borrows or lends)."""


def merged_results(cfg: PaperConfig) -> tuple[dict[str, StudyResult], dict[str, str]]:
    """This profile's stored results, plus, for every study it has not run, the result another profile under the
    same root has (first in :data:`MERGE_ORDER`): ``(results, profile each came from)``. So ``--quick`` and
    ``--rank --only ablation,continuation`` write one ``BENCHMARKS.md`` between them, each section naming its profile."""
    from dfmp.bench.paper.config import PROFILES

    results = stored_results(cfg)
    origin = dict.fromkeys(results, cfg.profile)
    if cfg.profile == "tiny":
        return results, origin
    for other in MERGE_ORDER:
        if other == cfg.profile:
            continue
        for name, r in stored_results(PROFILES[other].replace(root=cfg.root)).items():
            if name not in results:
                results[name], origin[name] = r, other
    return results, origin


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
    prefetched: set[Job] = set()
    for i, spec in enumerate(specs):
        if on_study is not None:
            on_study(spec, i, len(specs))
        jobs = [j for j in training_jobs(cfg, spec.name) if j not in prefetched]
        t_study = time.perf_counter()
        prefetch(cfg, jobs, spec.name in MAIN_RUN_STUDIES and (only is None or "multimodality" in only), ws.log)
        prefetched.update(jobs)
        prefetch_s = time.perf_counter() - t_study
        res = dataclasses.replace(spec.run(cfg, ws), name=spec.name, title=spec.title, claim=spec.claim)
        if res.provenance is not None and prefetch_s > 1:  # the training and evaluation done for this study
            res = dataclasses.replace(res, provenance=dataclasses.replace(res.provenance, wall_s=res.provenance.wall_s + prefetch_s))
        path = _result_path(cfg, spec.name)
        if path.exists() and res.provenance is not None:  # a re-run from the cache keeps what computing it cost
            before = StudyResult.from_json(json.loads(path.read_text())).provenance
            if before is not None and before.wall_s > res.provenance.wall_s:
                res = dataclasses.replace(res, provenance=dataclasses.replace(res.provenance, wall_s=before.wall_s))
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res.to_json(), indent=1))
        results, origin = merged_results(cfg)
        write_markdown(cfg, studies_in_section_order(), results, md_path, time.perf_counter() - t0, started, origin)
    if on_study is not None:
        on_study(specs[-1], len(specs), len(specs))
    return stored_results(cfg)
