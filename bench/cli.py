"""``dfmp bench ...`` commands (registered via the ``dfmp.commands`` entry point).

Keep heavy imports inside the command bodies.
"""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add the benchmark commands to the root ``dfmp`` app."""
