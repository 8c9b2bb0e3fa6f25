"""``dfmp tokenizers ...``: compare the reconstruction error of every tokenizer on a dataset.

Example::

    dfmp tokenizers compare --dataset data/pick_place.zarr --vocab 16,64,256,1024 --json

Heavy libraries (torch, zarr, matplotlib) are imported inside the command bodies.
"""

from __future__ import annotations

import typer


def register_tokenizers(app: typer.Typer) -> None:
    """Add the ``tokenizers`` command group to ``app``."""
    sub = typer.Typer(help="Action tokenizers: compare reconstruction error.", no_args_is_help=True)
    app.add_typer(sub, name="tokenizers")
