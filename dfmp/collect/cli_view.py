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
) -> None:
    """Stream joint states, commands, the policy's chunk, cameras and controller status to Foxglove.

    Open Foxglove -> Open connection -> Foxglove WebSocket -> ws://127.0.0.1:8765, then
    Layout -> Import from file -> the layout path printed (dfmp/collect/foxglove_layout.json). Stop with Ctrl-C.

    Example: [bold]dfmp view --robot ur5[/bold]
    """
    from dfmp.bus.keys import check_id
    from dfmp.collect.view import ViewConfig, run_view

    try:
        check_id(robot)
        if not 0 <= port <= 65535:
            raise DfmpError(f"--port must be in 0..65535, got {port}")
        if status_hz < 0:
            raise DfmpError(f"--status-hz must be >= 0, got {status_hz}")

        def ready(bound: int) -> None:
            typer.secho(f"live view of dfmp/{robot}/** on ws://{host}:{bound} (layout: {LAYOUT}); Ctrl-C stops", fg="green")

        counts = run_view(ViewConfig(robot_id=robot, host=host, port=port, status_hz=status_hz), ready=ready)
    except (DfmpError, ValueError, OSError, RuntimeError) as e:
        raise fail(e) from None
    typer.echo("forwarded: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))


def register(app: typer.Typer) -> None:
    """Add `dfmp view` to the root app."""
    app.command("view")(view)
