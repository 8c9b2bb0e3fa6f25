"""Logging set-up shared by every command and node: rich output on a terminal, plain lines otherwise.

    from dfmp.log import setup_logging
    setup_logging("info")          # once, in a command or a node's main
"""

from __future__ import annotations

import logging
import os
import sys

LEVELS = ("debug", "info", "warning", "error")


def setup_logging(level: str | None = None, process_name: str | None = None) -> None:
    """Configure the root logger. ``level`` defaults to ``$DFMP_LOG`` or ``warning``."""
    level = (level or os.environ.get("DFMP_LOG") or "warning").lower()
    if level not in LEVELS:
        raise ValueError(f"log level {level!r} is not one of {LEVELS}")
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    if sys.stderr.isatty():
        from rich.logging import RichHandler

        handler: logging.Handler = RichHandler(show_path=False, rich_tracebacks=False)
        fmt = f"[{process_name}] %(message)s" if process_name else "%(message)s"
    else:
        handler = logging.StreamHandler(sys.stderr)
        who = f"{process_name} " if process_name else ""
        fmt = f"%(asctime)s {who}%(levelname)s %(name)s: %(message)s"
    handler.setFormatter(logging.Formatter(fmt))
    root.addHandler(handler)
    root.setLevel(level.upper())


def make_console(stderr: bool = False, **options):
    """A rich ``Console`` for a command's messages: ``print`` never hard-wraps a line (a path in a message
    survives copy-paste at any terminal width, and no message depends on ``COLUMNS``); tables are still laid out
    to the width. ``options``: more ``Console`` arguments (``quiet``, ...)."""
    from rich.console import Console

    return Console(stderr=stderr, soft_wrap=True, **options)
