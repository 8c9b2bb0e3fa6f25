"""`dfmp view`: the live view in Foxglove (see dfmp.collect.view).

    dfmp view --robot ur5                      ws://127.0.0.1:8765, open it in Foxglove
    dfmp view --robot ur5 --port 8766 --host 0.0.0.0   (beyond loopback only when asked)

Keep imports of heavy libraries inside the command function.
"""

from __future__ import annotations

from pathlib import Path

import typer

from dfmp.cli import fail
from dfmp.errors import DfmpError

LAYOUT = Path(__file__).with_name("foxglove_layout.json")  # shipped with the package


def view(
    robot: str = typer.Option("ur5", "--robot", help="Robot id whose bus to show (dfmp/<robot>/...)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address the WebSocket server binds (loopback by default)."),
    port: int = typer.Option(8765, "--port", help="WebSocket port (0 = a free one, printed)."),
    status_hz: float = typer.Option(2.0, "--status-hz", help="How often to ask the controller's status [Hz] (0 = never)."),
    state_hz: float = typer.Option(30.0, "--state-hz", help="Forward at most this many joint state / command / pose messages per second per key [Hz] (the state comes at 500 Hz)."),
    camera_hz: float = typer.Option(10.0, "--camera-hz", help="Forward at most this many frames per second per camera [Hz]."),
    all_streams: bool = typer.Option(False, "--all-streams", help="Also view the leader, the task objects and the end-effector poses."),
    episode: Path = typer.Option(None, "--episode", help="Play this recorded episode (.mcap) into the view instead of the live bus."),
    speed: float = typer.Option(1.0, "--speed", help="Playback speed of --episode (1 = as recorded)."),
    once: bool = typer.Option(False, "--once", help="Play --episode once, then exit (default: loop until Ctrl-C)."),
) -> None:
    """Stream joint states, commands, the policy's chunk, cameras and controller status to Foxglove.

    Open Foxglove -> Open connection -> Foxglove WebSocket -> ws://127.0.0.1:8765, then
    Layout -> Import from file -> the layout path printed (dfmp/collect/foxglove_layout.json). Stop with Ctrl-C.

    Examples:
      [bold]dfmp view --robot ur5[/bold]
      [bold]dfmp view --episode data/pp/episodes/episode_0003.mcap --speed 2[/bold]
    """
    from dfmp.bus.keys import check_id
    from dfmp.collect.view import ViewConfig, run_view, serve_episode

    try:
        check_id(robot)
        if not 0 <= port <= 65535:
            raise DfmpError(f"--port must be in 0..65535, got {port}")
        if not 0 <= status_hz <= 1000:
            raise DfmpError(f"--status-hz must be in [0, 1000] Hz, got {status_hz}")
        for name, v in (("--state-hz", state_hz), ("--camera-hz", camera_hz)):
            if not 0 < v <= 1000:
                raise DfmpError(f"{name} must be in (0, 1000] Hz, got {v}")
        if not speed > 0:
            raise DfmpError(f"--speed must be > 0, got {speed}")
        what = f"episode {episode}" if episode is not None else f"live view of dfmp/{robot}/**"

        def ready(bound: int) -> None:
            typer.secho(f"{what} on ws://{host}:{bound} (layout: {LAYOUT}); Ctrl-C stops", fg="green")

        if episode is not None:
            if not episode.is_file():
                raise DfmpError(f"{episode} does not exist")
            sent = serve_episode(episode, host=host, port=port, speed=speed, loop=not once, ready=ready)
            typer.echo(f"sent {sent} messages")
            return
        counts = run_view(ViewConfig(robot_id=robot, host=host, port=port, status_hz=status_hz,
                                    state_hz=state_hz, camera_hz=camera_hz, all_streams=all_streams), ready=ready)
    except (DfmpError, ValueError, OSError, RuntimeError) as e:
        raise fail(e) from None
    typer.echo("forwarded: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))


def register(app: typer.Typer) -> None:
    """Add `dfmp view` to the root app."""
    app.command("view")(view)
