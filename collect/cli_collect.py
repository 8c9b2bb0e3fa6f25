"""`dfmp collect` and `dfmp replay` (filled in once the sim and the bus are in)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add `collect` and `replay` to the root app."""
