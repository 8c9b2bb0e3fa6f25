"""``dfmp tokenizers ...``: list the action tokenizers and compare their reconstruction error.

Examples::

    dfmp tokenizers list
    dfmp tokenizers compare --dataset data/pick_place.zarr --vocab 16,64,256,1024 --json
    dfmp tokenizers compare --dataset data/pick_place.zarr --plot runs/tokenizers.png --only bin,kdtree

Heavy libraries (torch, zarr, matplotlib) are imported inside the command bodies.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from dfmp.errors import DfmpError


def _parse_list(text: str, what: str) -> list[str]:
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise typer.BadParameter(f"{what} must be a comma-separated list, got {text!r}")
    return items


def compare_command(
    dataset: Path = typer.Option(..., "--dataset", "-d", help="zarr replay store with data/action and meta/episode_ends."),
    vocab: str = typer.Option("16,64,256,1024", "--vocab", "-V", help="Comma-separated vocabulary sizes."),
    only: str = typer.Option(None, "--only", help="Comma-separated tokenizer names (default: all eight)."),
    horizon: int = typer.Option(16, "--horizon", help="T_p, actions per chunk."),
    max_chunks: int = typer.Option(20_000, "--max-chunks", help="Fit and score on at most this many chunks (seeded subset)."),
    vq_steps: int = typer.Option(400, "--vq-steps", help="Adam steps for the VQ tokenizers' fit."),
    seed: int = typer.Option(0, "--seed", help="Seed of the chunk subset and the VQ training."),
    threads: int = typer.Option(1, "--threads", help="torch CPU threads (the VQ models are tiny: 1 is fastest)."),
    as_json: bool = typer.Option(False, "--json", help='Print {"bin": {"16": 0.0123, ...}, ...} to stdout (null = unsupported).'),
    plot: Path = typer.Option(None, "--plot", help="Write a PNG with one line per tokenizer."),
) -> None:
    """Reconstruction MSE (normalized action units) of every tokenizer at every vocabulary size.

    Example: dfmp tokenizers compare --dataset data/pick_place.zarr --vocab 16,64,256,1024 --json
    """
    from dfmp.log import make_console

    err = make_console(stderr=True)
    try:
        try:
            sizes = [int(v) for v in _parse_list(vocab, "--vocab")]
        except ValueError:
            raise typer.BadParameter(f"--vocab must be comma-separated integers, got {vocab!r}") from None
        from dfmp.cli import png_out
        from dfmp.train.trainer import MAX_VOCAB

        bad = [v for v in sizes if not 2 <= v <= MAX_VOCAB]
        if bad:
            raise typer.BadParameter(f"--vocab sizes must lie in 2..{MAX_VOCAB} (one token value is no code), got {bad}")
        for flag, value, low in (("--horizon", horizon, 1), ("--max-chunks", max_chunks, 1), ("--vq-steps", vq_steps, 1)):
            if value < low:
                raise typer.BadParameter(f"{flag} must be >= {low}, got {value}")
        if plot is not None:
            plot = png_out(plot, "--plot", "tokenizers.png")
        import torch
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        from dfmp.train.tokenizers.base import available_tokenizers
        from dfmp.train.tokenizers.compare import (
            action_chunks,
            compare_tokenizers,
            fit_options,
            plot_comparison,
        )

        if threads < 1:
            raise typer.BadParameter(f"--threads must be >= 1, got {threads}")
        torch.set_num_threads(threads)
        names = _parse_list(only, "--only") if only else available_tokenizers()
        chunks = action_chunks(dataset, horizon=horizon, max_chunks=max_chunks, seed=seed)
        err.print(f"{len(chunks)} chunks of shape {chunks.shape[1:]} (T_p, D_a) from {dataset}")
        options = fit_options(names, vq_steps, seed)
        columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                   TimeElapsedColumn())
        with Progress(*columns, console=err, transient=True) as bar:
            task = bar.add_task("fitting tokenizers", total=len(names) * len(sizes))
            result = compare_tokenizers(
                chunks, sizes, names, options,
                on_done=lambda n, v: bar.update(task, advance=1, description=f"{n} V={v}"),
            )
    except DfmpError as exc:
        from dfmp.cli import fail

        raise fail(exc) from None
    if not any(e is not None for row in result.mse.values() for e in row.values()):
        from dfmp.cli import fail

        why = next((w for r in result.skipped.values() for w in r.values()), "no result")
        raise fail(f"no tokenizer supports vocabulary sizes {sizes} on these chunks ({why}); try --vocab 16,64,256")
    for name, reasons in result.skipped.items():
        for v, why in reasons.items():
            err.print(f"[yellow]skipped[/yellow] {name} V={v}: {why}")
    if plot is not None:
        try:
            written = plot_comparison(result.mse, plot, title=f"{dataset.name}: T_p={horizon}")
        except OSError as e:
            from dfmp.cli import fail

            raise fail(f"cannot write --plot {plot}: {e.strerror or e}") from None
        err.print(f"plot -> {written}")
    if as_json:
        typer.echo(json.dumps(result.mse))
        return
    from rich.table import Table

    table = Table(title=f"reconstruction MSE, {dataset.name}, T_p={horizon}")
    table.add_column("tokenizer")
    for v in sizes:
        table.add_column(f"V={v}", justify="right")
    for name, row in result.mse.items():
        table.add_row(name, *("—" if row[str(v)] is None else f"{row[str(v)]:.2e}" for v in sizes))
    make_console().print(table)


def list_command() -> None:
    """List the registered action tokenizers with their tokens per chunk (T_p = 16, D_a = 7)."""
    from dfmp.train.tokenizers.base import TOKENIZERS, available_tokenizers, make_tokenizer

    for name in available_tokenizers():
        tok = make_tokenizer(name, 16, 7, 16)
        doc = (TOKENIZERS[name].__doc__ or "").strip().splitlines()[0]
        typer.echo(f"{name:14s} K={tok.num_tokens:3d}  {doc}")


def register_tokenizers(app: typer.Typer) -> None:
    """Add the ``tokenizers`` command group (``list``, ``compare``) to ``app``."""
    sub = typer.Typer(help="Action tokenizers: list them, compare their reconstruction error.", no_args_is_help=True)
    sub.command("compare")(compare_command)
    sub.command("list")(list_command)
    app.add_typer(sub, name="tokenizers")
