"""dfmp — the spine: CLI root, config, Zenoh bus, message types, clock and rate loop.

The spine imports nothing above it (not robots, sim, train, collect or deploy); the `dfmp`
root command finds the other packages' command groups through the ``dfmp.commands``
entry-point group, so ``dfmp --help`` never imports torch.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("dfmp")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
