"""``python -m dfmp`` is the ``dfmp`` command."""

from dfmp.cli import main

main()
