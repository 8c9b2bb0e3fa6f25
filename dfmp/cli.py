"""The ``dfmp`` root command.

Command groups are not imported here by name: each package lists a ``register(app)`` function in
the ``dfmp.commands`` entry-point group of its distribution (see ``pyproject.toml``). Modules
reached that way must import heavy libraries (torch, mujoco) inside the command bodies, so that
``dfmp --help`` stays fast.
"""

from __future__ import annotations

import sys
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import typer
from typer import _click as click  # Typer >= 0.25 vendors click: its exceptions live here
from typer.core import TyperGroup

from dfmp import __version__
from dfmp.errors import DfmpError

ENTRY_POINT_GROUP = "dfmp.commands"


def parse_settings(items: list[str] | None, flag: str = "--set") -> dict:
    """``KEY=JSON`` strings (repeatable ``--set`` options) -> dict; a value that is not JSON stays a string
    (``loss=ce`` is ``{"loss": "ce"}``, ``samples=16`` is ``{"samples": 16}``)."""
    import json
    import math

    out: dict = {}
    for item in items or []:
        if "=" not in item:
            raise typer.BadParameter(f"{flag} wants KEY=JSON, got {item!r}")
        key, raw = item.split("=", 1)
        if not key:
            raise typer.BadParameter(f"{flag} wants KEY=JSON, got {item!r} (no KEY)")

        def finite(text: str, item: str = item) -> float:
            value = float(text)
            if not math.isfinite(value):
                raise typer.BadParameter(f"{flag} {item!r}: settings must be finite numbers")
            return value

        try:
            out[key] = json.loads(raw, parse_constant=finite, parse_float=finite)
        except json.JSONDecodeError:
            out[key] = raw
        if isinstance(out[key], str) and out[key].strip().lower() in ("nan", "inf", "+inf", "-inf", "infinity"):
            raise typer.BadParameter(f"{flag} {item!r}: settings must be finite numbers")
    return out


def png_out(path: Path, flag: str = "--plot", default_name: str = "plot.png") -> Path:
    """The PNG file an output option such as ``--plot`` will write, checked before any work is done.

    An existing folder gets ``default_name`` inside it; a name without a suffix gets ``.png`` (what
    matplotlib would add silently). Raises :class:`DfmpError` for another format, a path whose parent is
    a file, or one that cannot be written. The caller prints the returned path: the file actually written.
    """
    import os

    path = Path(path)
    if path.is_dir():
        path = path / default_name
    elif not path.suffix:
        path = path.with_suffix(".png")
    if path.suffix.lower() != ".png":
        raise DfmpError(f"{flag} writes a PNG image: end the name in .png, got {str(path)!r}")
    if path.exists() and not path.is_file():
        raise DfmpError(f"{flag} {str(path)!r} exists and is not a file")
    base = next((p for p in path.absolute().parents if p.exists()), None)
    if base is None or not base.is_dir():
        raise DfmpError(f"{flag} {str(path)!r}: {str(base)!r} is a file, not a folder")
    if not os.access(base, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise DfmpError(f"{flag} {str(path)!r} cannot be written ({str(base)!r} is read-only); choose another path")
    return path


class OneLineErrors(TyperGroup):
    """The root group: a usage error is printed as ``error: <message>`` on one line, never wrapped to the
    terminal width (Typer's rich error panel hard-wraps a long path, so it no longer survives copy-paste,
    and what a test or a log sees depends on ``COLUMNS``). Help pages keep their rich layout."""

    def main(self, args: Any = None, prog_name: str | None = None, complete_var: str | None = None,
             standalone_mode: bool = True, **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.NoArgsIsHelpError as e:
            e.show()
            sys.exit(e.exit_code)
        except click.ClickException as e:
            ctx = getattr(e, "ctx", None)
            if ctx is not None:
                click.echo(ctx.get_usage(), err=True)
                click.echo(f"Try '{ctx.command_path} {ctx.help_option_names[0]}' for help.", err=True)
            click.echo(f"error: {e.format_message()}", err=True)
            sys.exit(e.exit_code)
        except typer.Abort:
            click.echo("Aborted.", err=True)
            sys.exit(1)
        except DfmpError as e:  # a deliberate refusal that a command did not catch itself: still one line
            sys.exit(fail(e).exit_code)
        sys.exit(rv if isinstance(rv, int) else 0)


def fail(err: Exception | str, code: int = 2) -> typer.Exit:
    """Print a user-facing error as one unwrapped line (``error: ...``, red on a terminal) and return the
    :class:`typer.Exit` to raise: ``raise fail(e)``. Every command group uses this one helper."""
    typer.secho(f"error: {err}", fg="red", err=True)
    return typer.Exit(code)


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"dfmp {__version__}")
        raise typer.Exit()


def build_app() -> typer.Typer:
    """Create the root app and let every registered package add its commands."""
    app = typer.Typer(
        name="dfmp",
        cls=OneLineErrors,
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
