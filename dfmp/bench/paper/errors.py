"""The exception base of ``dfmp.bench.paper``."""

from __future__ import annotations

from dfmp.errors import DfmpError


class PaperBenchError(DfmpError):
    """A paper-benchmark configuration, cache entry or sub-run is invalid or failed."""
