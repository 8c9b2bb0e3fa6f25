"""The ``dfmp`` root command.

Command groups are not imported here by name: each package lists a ``register(app)`` function in
the ``dfmp.commands`` entry-point group of its distribution (see ``pyproject.toml``). Modules
reached that way must import heavy libraries (torch, mujoco) inside the command bodies, so that
``dfmp --help`` stays fast.
"""

from __future__ import annotations

from importlib.metadata import entry_points

import typer

from dfmp import __version__

ENTRY_POINT_GROUP = "dfmp.commands"


def parse_settings(items: list[str] | None, flag: str = "--set") -> dict:
    """``KEY=JSON`` strings (repeatable ``--set`` options) -> dict; a value that is not JSON stays a string
    (``loss=ce`` is ``{"loss": "ce"}``, ``samples=16`` is ``{"samples": 16}``)."""
    import json

    out: dict = {}
    for item in items or []:
        if "=" not in item:
            raise typer.BadParameter(f"{flag} wants KEY=JSON, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"dfmp {__version__}")
        raise typer.Exit()


def build_app() -> typer.Typer:
    """Create the root app and let every registered package add its commands."""
    app = typer.Typer(
        name="dfmp",
        help="Teleop data collection, DFMP training and deployment for robot arms.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
        rich_markup_mode="rich",
    )

    @app.callback()
    def _root(
        version: bool = typer.Option(
            False, "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."
        ),
    ) -> None:
        """dfmp: collect demonstrations, train a Discrete Flow Matching Policy, deploy it at 30 Hz."""

    eps = sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: (ep.name != "core", ep.name))
    for ep in eps:
        register = ep.load()
        register(app)
    return app


def main() -> None:
    """Console-script entry point."""
    build_app()()
