"""`dfmp` commands owned by the `collect` package (registered via the `dfmp.commands` entry point).

    dfmp ports                                           serial ports (Gello's U2D2)
    dfmp calibrate gello --robot ur5 --port /dev/ttyUSB0 offsets from the calibration pose
    dfmp calibrate gello --robot panda_bimanual --arm left --port /dev/ttyUSB0   one arm's Gello of several
    dfmp recover data/episodes/episode_0003.mcap        rebuild a crashed file's index
    dfmp dataset export data/episodes --out data/d.zarr  MCAP episodes -> zarr
    dfmp dataset info data/d.zarr --plot actions.png
    dfmp collect / dfmp replay                           (see dfmp.collect.cli_collect)

Keep imports of heavy libraries (torch, mujoco, pinocchio) inside the command functions.
"""

from __future__ import annotations

from pathlib import Path

import typer

from dfmp.cli import fail
from dfmp.errors import DfmpError


def ports() -> None:
    """List serial ports (a Gello's U2D2 shows up as an FTDI device).

    Example: [bold]dfmp ports[/bold]
    """
    from serial.tools import list_ports

    found = sorted(list_ports.comports(), key=lambda p: p.device)
    if not found:
        typer.echo("no serial ports found")
        return
    for p in found:
        typer.echo(f"{p.device}\t{p.description}\t{p.hwid}")


def calibrate_gello_cmd(
    robot: str = typer.Option(..., "--robot", help="Follower robot: any registered robot with Gello defaults, e.g. ur5 or panda."),
    port: str = typer.Option(..., "--port", help="Serial port of the Gello, e.g. /dev/ttyUSB0 (see `dfmp ports`)."),
    arm: str = typer.Option("", "--arm", help="Which arm's Gello, for a robot of several arms (e.g. left); one at a time."),
    baud: int = typer.Option(0, "--baud", help="Bus rate \\[bit/s] (0 = the config's)."),
    config: Path = typer.Option(None, "--config", help="Start from this config JSON instead of the robot's."),
    out: Path = typer.Option(None, "--out", help="Where to save (default ~/.config/dfmp/gello/<robot>[.<arm>].json)."),
    gripper: bool = typer.Option(True, "--gripper/--no-gripper", help="Also record the trigger's open/closed readings."),
    yes: bool = typer.Option(False, "--yes", "-y", help="Do not wait for Enter before reading."),
) -> None:
    """Find a Gello's joint offsets (multiples of π/2) from its calibration pose and save them.

    Hold the leader in the robot's calibration pose (printed first), then press Enter.

    Examples: [bold]dfmp calibrate gello --robot ur5 --port /dev/ttyUSB0[/bold]
              [bold]dfmp calibrate gello --robot panda_bimanual --arm left --port /dev/ttyUSB0[/bold]
    """
    import numpy as np

    from dfmp.collect.leaders.gello import GelloLeader, calibrate_gello, gripper_from_readings
    from dfmp.collect.leaders.gello_config import GelloConfig

    try:
        cfg = GelloConfig.from_file(config) if config else GelloConfig.load(robot, arm)
        with GelloLeader(cfg, port, baud=baud or None) as leader:  # open the port first: fail before asking
            which = f"{robot} {cfg.arm}" if cfg.arm else robot
            typer.echo(f"hold the {which} Gello in the pose {np.round(cfg.calibration_pose_rad, 3).tolist()} rad")
            if not yes:
                typer.prompt("press Enter when it is there", default="", show_default=False)
            new, cal = calibrate_gello(leader)
            typer.echo(f"offsets [rad]: {np.round(cal.offsets_rad, 4).tolist()}")
            typer.echo(f"residual [rad]: {np.round(cal.residual_rad, 3).tolist()}")
            if cal.residual_rad.max() > 0.3:
                typer.secho("warning: a residual above 0.3 rad — was the leader really in the pose?", fg="yellow")
            if gripper and cfg.gripper is not None:
                if not yes:
                    typer.prompt("open the gripper trigger fully, press Enter", default="", show_default=False)
                g_open = int(leader.read_ticks()[-1])
                if not yes:
                    typer.prompt("close the gripper trigger fully, press Enter", default="", show_default=False)
                g_closed = int(leader.read_ticks()[-1])
                if g_open != g_closed:
                    new = new.with_gripper(gripper_from_readings(cfg.gripper.id, g_open, g_closed))
                    typer.echo(f"gripper: open {g_open} ticks, closed {g_closed} ticks")
                else:
                    typer.secho("gripper readings open == closed; kept the old gripper calibration", fg="yellow")
        path = new.save(out)
    except DfmpError as e:
        raise fail(e) from None
    typer.secho(f"saved {path}", fg="green")


def recover_cmd(
    file: Path = typer.Argument(..., help="The crashed .mcap episode."),
    out: Path = typer.Option(None, "--out", help="Write the repaired file here (default: replace FILE)."),
) -> None:
    """Rebuild a crashed or damaged episode: keep every readable chunk, write a valid MCAP.

    A complete file is left as it is; in place, the original stays as FILE.orig until the
    rebuilt file is verified; nothing is kept that holds fewer messages than a reader gets.

    Example: [bold]dfmp recover data/pick_place/episodes/episode_0003.mcap[/bold]
    """
    from dfmp.collect.recover import recover

    try:
        if out is not None and out.exists() and out.absolute() != file.absolute():
            raise DfmpError(f"--out {out} already exists; recover never overwrites a file: choose a new name or remove it")
        r = recover(file, out)
    except DfmpError as e:
        raise fail(e) from None
    if r.was_complete:
        typer.secho(f"{r.path}: complete ({r.messages} messages), left as it is", fg="green")
        return
    damage = f"; skipped {r.skipped_chunks} unreadable chunk(s), kept {r.crc_mismatch_chunks} with a bad CRC" if r.skipped_chunks or r.crc_mismatch_chunks else ""
    typer.secho(f"{r.path}: {r.messages} messages, {r.metadata} metadata records kept (stopped at: {r.stopped_because}){damage}", fg="green")


dataset_app = typer.Typer(help="Datasets: export MCAP episodes to zarr, inspect a dataset.", no_args_is_help=True)


@dataset_app.command("export")
def dataset_export(
    episodes: Path = typer.Argument(..., help="A directory of episode_*.mcap files (or one file)."),
    out: Path = typer.Option(..., "--out", help="The .zarr dataset to create or append to."),
    hz: float = typer.Option(30.0, "--hz", help="Control rate to resample to [Hz]."),
    image_size: str = typer.Option("96x96", "--image-size", help="HxW of exported images, or 'none'."),
    include_partial: bool = typer.Option(False, "--include-partial", help="Also export partial episodes (recovered after a crash, or never ended)."),
    fmt: str = typer.Option("zarr", "--format", help="zarr, or lerobot: a LeRobotDataset v3.0 folder at --out (EPISODES may then also be a .zarr)."),
    action_space: str = typer.Option("joint", "--action-space", help="joint (the commanded joint targets) or ee (the TCP pose each "
                                     "target reaches, per arm: xyz, wxyz, gripper); a dataset holds one of them."),
) -> None:
    """Resample episodes to the control rate and append them to a zarr (format 2) dataset.

    Files the dataset already holds (same content hash) are skipped, so re-running after a
    failure adds only what is missing.

    Example: [bold]dfmp dataset export data/pick_place/episodes --out data/pick_place.zarr[/bold]
    """
    if fmt != "zarr":  # other formats: dfmp.collect.cli_lerobot
        from dfmp.collect.cli_lerobot import export_other

        if action_space != "joint":
            raise fail(f"--action-space {action_space} is for --format zarr; a LeRobot dataset holds the joint commands")

        return export_other(fmt, episodes, out, hz, image_size, include_partial)
    from rich.progress import Progress

    from dfmp.collect.export import ExportConfig, export_episodes

    try:
        hw = None if image_size.lower() == "none" else _parse_hw(image_size)
        cfg = ExportConfig(control_hz=hz, image_hw=hw, action_space=action_space)  # type: ignore[arg-type]
        if not episodes.exists():
            raise DfmpError(f"{episodes} does not exist; pass a folder of episode_*.mcap files or one .mcap file")
        _check_store_out(out)
        files = sorted(episodes.glob("episode_*.mcap")) if episodes.is_dir() else [episodes]
        if not files:
            raise DfmpError(f"no episode_*.mcap files in {episodes}")
        with Progress() as bar:
            task = bar.add_task("exporting", total=len(files))
            rep = export_episodes(files, out, cfg, progress=lambda k: bar.advance(task), include_partial=include_partial)
    except (DfmpError, ValueError) as e:
        raise fail(e) from None
    except OSError as e:  # e.g. --out on a read-only or virtual file system
        raise fail(f"cannot write the dataset {out}: {e.strerror or e}; choose another --out") from None
    if rep.repaired.ends_dropped or rep.repaired.rows_dropped:
        typer.secho(f"repaired {rep.path} after an interrupted write: dropped {rep.repaired.ends_dropped} uncommitted episode end(s), "
                    f"{rep.repaired.rows_dropped} uncommitted row(s)", fg="yellow")
    if rep.skipped_exported:
        typer.echo(f"skipped {len(rep.skipped_exported)} file(s) already in the dataset: {_names(rep.skipped_exported)}")
    if rep.skipped_partial:
        typer.secho(f"skipped {len(rep.skipped_partial)} partial episode(s) (recovered or never ended): {_names(rep.skipped_partial)}; "
                    "pass --include-partial to export them", fg="yellow")
    typer.secho(f"{rep.path}: +{rep.episodes} episodes, +{rep.steps} steps in {rep.seconds:.1f} s", fg="green")


def _parse_hw(size: str) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise DfmpError(f"--image-size must look like 96x96 (HxW) or 'none', got {size!r}") from None
    return h, w


def _check_store_out(out: Path) -> None:
    """Refuse an ``--out`` that is a file, a non-empty folder that is not a zarr store, or not writable."""
    import os

    if out.exists() and not out.is_dir():
        raise DfmpError(f"--out {out} is a file; a dataset is a .zarr folder: choose another --out")
    if out.is_dir() and not (out / ".zgroup").exists() and any(out.iterdir()):
        raise DfmpError(f"--out {out} is a folder that is not a dfmp dataset (no .zgroup); export never turns "
                        "an existing folder into one: choose a new .zarr path")
    base = next(p for p in (out.absolute(), *out.absolute().parents) if p.exists())
    if not base.is_dir() or not os.access(base, os.W_OK | os.X_OK):
        raise DfmpError(f"--out {out}: {base} is not writable; choose another --out")


def _names(paths: tuple[Path, ...], most: int = 5) -> str:
    """``a.mcap, b.mcap, ... (+n more)``."""
    shown = ", ".join(p.name for p in paths[:most])
    return shown + (f" (+{len(paths) - most} more)" if len(paths) > most else "")


@dataset_app.command("info")
def dataset_info_cmd(
    dataset: Path = typer.Argument(..., help="A .zarr dataset."),
    plot: Path = typer.Option(None, "--plot", help="Also draw the action trajectories into this PNG."),
) -> None:
    """Print a dataset's episodes, lengths, keys and action ranges.

    Example: [bold]dfmp dataset info data/pick_place.zarr --plot actions.png[/bold]
    """
    import numpy as np

    from dfmp.cli import png_out
    from dfmp.collect.export import dataset_info, plot_dataset

    try:
        if plot is not None:
            plot = png_out(plot, "--plot", "actions.png")
        info = dataset_info(dataset)
        typer.echo(f"{info.path}: robot={info.attrs.get('robot')} task={info.attrs.get('task')} control_hz={info.attrs.get('control_hz')}")
        n = len(info.lengths)
        if n:
            typer.echo(f"episodes: {n}, steps: {int(info.lengths.sum())}, length min/mean/max: {info.lengths.min()}/{info.lengths.mean():.1f}/{info.lengths.max()}")
        else:
            typer.echo("episodes: 0")
        for k, shape in sorted(info.keys.items()):
            typer.echo(f"  data/{k}: {shape}")
        if info.action_min.size:
            typer.echo(f"action min: {np.round(info.action_min, 3).tolist()}")
            typer.echo(f"action max: {np.round(info.action_max, 3).tolist()}")
        if info.flagged:
            which = ", ".join(f"{i} ({n})" for i, n in info.flagged)
            typer.secho(f"flagged: {len(info.flagged)} episode(s) had commands the robot's safety layer rejected "
                        f"(episode (rejections)): {which}", fg="yellow")
        if plot is not None:
            if not n:
                raise DfmpError(f"{dataset} has no episodes to plot")
            try:
                written = plot_dataset(dataset, plot)
            except OSError as e:
                raise DfmpError(f"cannot write --plot {plot}: {e.strerror or e}") from None
            typer.echo(f"plot: {written}")
    except DfmpError as e:
        raise fail(e) from None


def register(app: typer.Typer) -> None:
    """Add this package's commands to the root `dfmp` app."""
    app.command("ports")(ports)
    calibrate = typer.Typer(help="Calibrate a leader device.", no_args_is_help=True)
    calibrate.command("gello")(calibrate_gello_cmd)
    app.add_typer(calibrate, name="calibrate")
    app.command("recover")(recover_cmd)
    app.add_typer(dataset_app, name="dataset")
    from dfmp.collect import cli_lerobot

    cli_lerobot.register(dataset_app)
    from dfmp.collect import cli_view

    cli_view.register(app)
    from dfmp.collect import cli_collect

    cli_collect.register(app)
