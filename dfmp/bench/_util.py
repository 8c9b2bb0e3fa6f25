"""Helpers shared by the benchmark modules."""

from __future__ import annotations

import os

import numpy as np


def quick() -> bool:
    """True when ``DFMP_BENCH_QUICK=1``: benchmarks take fewer samples."""
    return os.environ.get("DFMP_BENCH_QUICK", "") not in ("", "0")


def pct(samples_s: list[float] | np.ndarray, q: float, scale: float = 1e3) -> float:
    """Percentile ``q`` of samples in seconds, scaled (default: to milliseconds)."""
    return float(np.percentile(np.asarray(samples_s), q) * scale)


def row(bench: str, metric: str, value: float, unit: str, target: str = "") -> dict:
    return {"bench": bench, "metric": metric, "value": float(value), "unit": unit, "target": target}
