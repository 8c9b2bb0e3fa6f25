"""The spine's own commands: ``doctor``, ``nodes``, ``echo``."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add the spine's commands to the root app (imports stay lazy)."""
    from dfmp.commands import doctor, echo, nodes

    app.command("doctor")(doctor.doctor)
    app.command("nodes")(nodes.nodes)
    app.command("echo")(echo.echo)
