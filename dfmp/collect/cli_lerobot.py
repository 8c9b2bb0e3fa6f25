"""`dfmp dataset export --format lerobot` and `dfmp dataset import --format lerobot` (see dfmp.collect.lerobot).

    dfmp dataset export data/pp/dataset.zarr --format lerobot --out data/pp_lerobot
    dfmp dataset export data/pp/episodes --format lerobot --out data/pp_lerobot   (MCAP -> zarr -> LeRobot)
    dfmp dataset import --format lerobot data/aloha --out data/aloha.zarr

Keep imports of heavy libraries (lerobot, torch) inside the command functions.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import typer

from dfmp.cli import fail
from dfmp.errors import DfmpError

FORMATS = ("zarr", "lerobot")


def _hw(size: str) -> tuple[int, int] | None:
    if size.strip().lower() == "none":
        return None
    try:
        h, w = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise DfmpError(f"--image-size must look like 96x96 (HxW) or none, got {size!r}") from None
    if h <= 0 or w <= 0:
        raise DfmpError(f"--image-size must be positive, got {size!r}")
    return h, w


def export_other(fmt: str, source: Path, out: Path, hz: float, image_size: str, include_partial: bool) -> None:
    """`dfmp dataset export --format FMT` for a format other than zarr: SOURCE is a .zarr dataset or MCAP episodes."""
    if fmt != "lerobot":
        raise fail(DfmpError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}"))
    from rich.progress import Progress

    from dfmp.collect.lerobot import export_lerobot

    repo_id = f"dfmp/{out.name}"
    try:
        if not source.exists():
            raise DfmpError(f"{source} does not exist")
        if out.exists():
            raise DfmpError(f"{out} already exists; choose a new folder for the LeRobot dataset")
        with tempfile.TemporaryDirectory(prefix="dfmp-lerobot-") as tmp:
            dataset = source
            if not (source / "meta").is_dir():  # MCAP episodes: resample to the control rate first
                from dfmp.collect.export import ExportConfig, export_episodes

                files = sorted(source.glob("episode_*.mcap")) if source.is_dir() else [source]
                if not files:
                    raise DfmpError(f"{source} is neither a .zarr dataset nor a folder of episode_*.mcap files")
                dataset = Path(tmp) / "dataset.zarr"
                export_episodes(files, dataset, ExportConfig(control_hz=hz, image_hw=_hw(image_size)), include_partial=include_partial)
            with Progress() as bar:
                job = bar.add_task("writing LeRobot dataset", total=None)
                rep = export_lerobot(dataset, out, repo_id=repo_id, progress=lambda k: bar.advance(job, k))
    except (DfmpError, ValueError) as e:
        raise fail(e) from None
    cams = ", ".join(rep.cameras) or "no cameras"
    typer.secho(f"{rep.root}: {rep.episodes} episodes, {rep.frames} frames ({cams}) in {rep.seconds:.1f} s — "
                f"open with LeRobotDataset('{repo_id}', root='{rep.root}')", fg="green")


def dataset_import(
    source: Path = typer.Argument(..., help="The dataset to import (for lerobot: its local root, holding meta/info.json)."),
    out: Path = typer.Option(..., "--out", help="The .zarr dataset to write (replaced if it exists)."),
    fmt: str = typer.Option("lerobot", "--format", help="Format of SOURCE: lerobot (LeRobotDataset v3.0)."),
    image_size: str = typer.Option("none", "--image-size", help="Resize camera frames to HxW, e.g. 96x96, or 'none' to keep them."),
    repo_id: str = typer.Option("", "--repo-id", help="The dataset's repo id (a label only; default local/<folder>)."),
) -> None:
    """Turn a LeRobotDataset (v3.0, local root) into a dfmp zarr dataset that `dfmp train` uses.

    action -> data/action, observation.state -> data/state, observation.images.<cam> -> data/images_<cam>.

    Example: [bold]dfmp dataset import --format lerobot data/aloha --out data/aloha.zarr --image-size 96x96[/bold]
    """
    from dfmp.collect.lerobot import import_lerobot

    try:
        if fmt != "lerobot":
            raise DfmpError(f"--format must be lerobot, got {fmt!r}")
        if not source.exists():
            raise DfmpError(f"{source} does not exist")
        rep = import_lerobot(source, out, repo_id=repo_id or None, image_hw=_hw(image_size))
    except (DfmpError, ValueError) as e:
        raise fail(e) from None
    if rep.skipped:
        typer.secho(f"skipped features with no dfmp key: {', '.join(rep.skipped)}", fg="yellow")
    typer.secho(f"{rep.path}: {rep.episodes} episodes, {rep.steps} steps, data/{{{', '.join(rep.keys)}}} in {rep.seconds:.1f} s", fg="green")


def register(dataset_app: typer.Typer) -> None:
    """Add `dataset import` to the `dfmp dataset` group."""
    dataset_app.command("import")(dataset_import)
