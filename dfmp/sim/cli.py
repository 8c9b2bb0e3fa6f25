"""`dfmp sim ...` commands: run the scripted experts lock-step, render a rollout to look at.

Examples::

    dfmp sim expert --task pick_place --robot ur5 --episodes 100 --seed 0 --json
    dfmp sim expert --task cup_stack --robot panda_bimanual --episodes 100 --json
    dfmp sim view --task avoid --robot panda --out avoid.mp4 --camera front

Keep imports of heavy libraries (torch, mujoco, pinocchio) inside the command functions.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from dfmp.cli import fail
from dfmp.errors import DfmpError

sim_app = typer.Typer(help="MuJoCo sim: scripted experts and rollout rendering.", no_args_is_help=True)


def _parse_size(size: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"size must look like 320x240 (W x H), got {size!r}") from None
    if w < 8 or h < 8:
        raise typer.BadParameter(f"size must be at least 8x8, got {size!r}")
    return h, w


@sim_app.command("expert")
def expert_cmd(
    task: str = typer.Option("pick_place", "--task", "-t", help="Task name (pick_place, avoid, cup_stack)."),
    robot: str = typer.Option("ur5", "--robot", "-r", help="Robot name: any registered robot, e.g. ur5, panda or (cup_stack) panda_bimanual."),
    episodes: int = typer.Option(20, "--episodes", "-n", min=1, help="Number of episodes (seeds seed .. seed+n-1)."),
    seed: int = typer.Option(0, "--seed", "-s", help="First episode seed."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """Run the scripted expert lock-step and print the success rate and mode counts (JSON: also mode fractions).

    Example: dfmp sim expert --task avoid --robot panda --episodes 100 --json
    """
    from rich.progress import Progress

    from dfmp.log import make_console
    from dfmp.sim.rollout import rollout
    from dfmp.sim.tasks import make_task

    try:
        t = make_task(task, robot=robot)
        results = []
        with Progress(disable=as_json, transient=True) as progress:
            bar = progress.add_task(f"{task} / {robot}", total=episodes)
            for s in range(seed, seed + episodes):
                results.append(rollout(t, t.expert, seed=s))
                progress.advance(bar)
    except DfmpError as e:
        raise fail(e) from None
    modes = {m: sum(r.mode == m for r in results) for m in t.modes}
    undecided = sum(r.mode is None for r in results)
    if undecided:
        modes["none"] = undecided
    rate = sum(r.success for r in results) / episodes
    if as_json:
        fractions = {m: round(c / episodes, 4) for m, c in modes.items()}
        typer.echo(json.dumps({"success_rate": round(rate, 4), "episodes": episodes, "modes": modes, "mode_fractions": fractions}))
        return
    con = make_console()
    con.print(f"[bold]{task}[/bold] on [bold]{robot}[/bold]: success {rate:.1%} over {episodes} episodes (seeds {seed}..{seed + episodes - 1})")
    for m, c in modes.items():
        con.print(f"  mode {m}: {c}")
    failed = [r.seed for r in results if not r.success]
    if failed:
        con.print(f"  failed seeds: {failed[:20]}{' ...' if len(failed) > 20 else ''}")


@sim_app.command("view")
def view_cmd(
    out: Path = typer.Option(..., "--out", "-o", help="Output file: .mp4 (video) or .png (frame strip)."),
    task: str = typer.Option("pick_place", "--task", "-t", help="Task name (pick_place, avoid, cup_stack)."),
    robot: str = typer.Option("ur5", "--robot", "-r", help="Robot name: any registered robot, e.g. ur5, panda or (cup_stack) panda_bimanual."),
    seed: int = typer.Option(0, "--seed", "-s", help="Episode seed."),
    camera: str = typer.Option("front", "--camera", "-c", help="Camera: front, side or wrist."),
    size: str = typer.Option("320x240", "--size", help="Image size W x H \\[px]."),
) -> None:
    """Render one scripted-expert rollout for a person to look at.

    Example: dfmp sim view --task pick_place --robot panda --out pick.mp4
    """
    suffix = out.suffix.lower()
    if suffix not in (".mp4", ".png"):
        raise fail(DfmpError(f"--out must end in .mp4 or .png, got {out.name!r}"))
    from rich.status import Status

    from dfmp.log import make_console
    from dfmp.sim.rollout import rollout
    from dfmp.sim.tasks import make_task

    try:
        t = make_task(task, robot=robot, cameras=(camera,), image_size=_parse_size(size))
        with Status(f"rendering {task} / {robot} seed {seed}"):
            res = rollout(t, t.expert, seed=seed, record=True)
        frames = res.frames[camera]
        out.parent.mkdir(parents=True, exist_ok=True)
        if suffix == ".mp4":
            _write_mp4(out, frames, t.control_hz)
        else:
            _write_strip(out, frames)
    except DfmpError as e:
        raise fail(e) from None
    except OSError as e:
        raise fail(f"cannot write --out {out}: {e.strerror or e}; choose another path") from None
    make_console().print(f"wrote {out} ({len(frames)} frames, success={res.success}, mode={res.mode})")


def _write_mp4(path: Path, frames, fps: float) -> None:
    import cv2

    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise DfmpError(f"cannot open an mp4 writer for {path}")
    try:
        for f in frames:
            writer.write(f[:, :, ::-1])
    finally:
        writer.release()


def _write_strip(path: Path, frames, n: int = 6) -> None:
    import numpy as np
    from matplotlib.image import imsave

    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    imsave(path, np.concatenate([frames[i] for i in idx], axis=1))


def register(app: typer.Typer) -> None:
    """Add this package's commands to the root `dfmp` app."""
    app.add_typer(sim_app, name="sim")
