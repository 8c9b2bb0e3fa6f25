"""`dfmp` commands owned by the `robots` package (registered via the `dfmp.commands` entry point).

Keep imports of heavy libraries (torch, mujoco, pinocchio) inside the command functions.
"""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this package's commands to the root `dfmp` app."""
    from dfmp.robots.cli_driver import register as register_driver_commands

    register_driver_commands(app)
