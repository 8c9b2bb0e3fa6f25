"""``dfmp bench ...`` commands (registered via the ``dfmp.commands`` entry point).

    dfmp bench paper --quick                      # ≈ 1 h on 2 CPU cores -> BENCHMARKS.md, docs/bench/*.png
    dfmp bench paper                              # the full, GPU-sized run
    dfmp bench paper --tiny --out /tmp/B.md       # pipeline check in under a minute
    dfmp bench paper --quick --only speed,systems # refresh two sections

Keep heavy imports inside the command bodies.
"""

from __future__ import annotations

from pathlib import Path

import typer

from dfmp.cli import fail
from dfmp.errors import DfmpError

bench_app = typer.Typer(help="Benchmarks: reproduce the paper's claims (speed figures: python -m dfmp.bench).",
                        no_args_is_help=True)


@bench_app.command("paper")
def paper_cmd(
    quick: bool = typer.Option(False, "--quick", help="Small networks, fewer steps and trials: about an hour on 2 CPU cores."),
    tiny: bool = typer.Option(False, "--tiny", help="Pipeline check in under a minute (numbers mean nothing)."),
    rank: bool = typer.Option(False, "--rank", help="The quick networks with 50 episodes per figure and baselines trained "
                              "for DFMP's wall time, so intervals can rank the policies (cached, resumable; its headline "
                              "study: --only ablation, about 1.5 h on 2 CPU cores)."),
    out: Path = typer.Option(Path("BENCHMARKS.md"), "--out", help="Markdown file to write."),
    figures: Path = typer.Option(None, "--figures", help="Folder of the PNGs (default: docs/bench next to --out)."),
    only: str = typer.Option(None, "--only", help="Comma-separated studies: tokenizers, multimodality, success, "
                             "convergence, speed, systems, vision, ablation, continuation (default: all)."),
    root: Path = typer.Option(Path("runs/paper"), "--root", help="Cache of datasets, checkpoints and evaluations."),
    device: str = typer.Option(None, "--device", help="torch device for training and evaluation (default: the profile's; "
                               "full uses cuda)."),
    workers: int = typer.Option(None, "--workers", min=1, help="Processes that train and evaluate runs side by side "
                                "(default: the profile's; quick uses 2)."),
) -> None:
    """Reproduce the paper's claims on the sim tasks and write BENCHMARKS.md with tables and plots.

    Studies: tokenizers (Fig. 6), multimodality (Fig. 5), success (Table 1), convergence (Fig. 7),
    speed (Fig. 9), systems, vision (Table 1's camera row), ablation (what makes one DFMP chunk coherent),
    continuation (continuing a plan under inference latency). Datasets, checkpoints and evaluations are cached under
    --root, so a re-run reuses them and the Markdown is rewritten after every study.

    Example: [bold]dfmp bench paper --quick[/bold]
    """
    from dfmp.log import make_console

    console = make_console(stderr=True)
    try:
        if quick + tiny + rank > 1:
            raise DfmpError("choose one of --quick, --tiny and --rank")
        from dfmp.bench.paper.config import get_profile
        from dfmp.bench.paper.runner import run_paper
        from dfmp.bench.paper.study import select

        names = [s.strip() for s in only.split(",") if s.strip()] if only else None
        select(names)  # unknown names fail here, before any work
        cfg = get_profile("tiny" if tiny else "quick" if quick else "rank" if rank else "full")
        changes = {"root": root, **({"device": device} if device else {}), **({"workers": workers} if workers else {})}
        import torch

        try:
            want = torch.device(device or cfg.device)
        except RuntimeError:
            raise DfmpError(f"unknown torch device {device!r}; use cpu, cuda or cuda:N") from None
        if want.type == "cuda" and not torch.cuda.is_available():
            raise DfmpError(f"the {cfg.profile} profile would train on {want} and no CUDA device is available; "
                            "pass --device cpu (the full profile takes hours to days on a CPU) or use --quick")
        cfg = cfg.replace(**changes)
        figures_dir = figures if figures is not None else out.parent / "docs" / "bench"
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(TextColumn("[bold]paper[/bold] {task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), console=console) as bar:
            job = bar.add_task("starting", total=None)

            def on_study(spec, i: int, n: int) -> None:
                bar.update(job, total=n, completed=i, description=f"{spec.name}" if i < n else "done")

            run_paper(cfg, out, figures_dir, names, log=lambda m: bar.console.print(f"[dim]{m}[/dim]"), on_study=on_study)
    except DfmpError as e:
        raise fail(e) from None
    console.print(f"[green]wrote {out}[/green] (figures in {figures_dir}, cache {cfg.cache})")


def register(app: typer.Typer) -> None:
    """Add the benchmark commands to the root ``dfmp`` app."""
    app.add_typer(bench_app, name="bench")
