"""`dfmp` commands owned by the `train` package (registered via the `dfmp.commands` entry point).

Keep imports of heavy libraries (torch, mujoco, pinocchio) inside the command functions.
"""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this package's commands to the root `dfmp` app."""
    from dfmp.train.tokenizers_cli import register_tokenizers

    register_tokenizers(app)
    from dfmp.train.train_cli import register_train

    register_train(app)
