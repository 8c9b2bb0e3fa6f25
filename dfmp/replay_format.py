"""The on-disk dataset format both the writer (``collect``) and the reader (``train``) obey, in one place.

A dataset is a zarr store in Diffusion Policy's replay-buffer layout: ``data/<key>`` arrays
concatenated over time (N, ...), and ``meta/episode_ends`` (E,) int64, the exclusive end row of each
episode. An episode is committed when its end is written, which the writer does last; rows past the
last committed end are not part of the dataset, and readers ignore them.
"""

from __future__ import annotations

import numpy as np

FORMAT_VERSION = 1


def committed_ends(ends: np.ndarray, rows: int) -> np.ndarray:
    """The committed prefix of ``episode_ends`` (E,): strictly increasing from > 0 and <= ``rows``.

    A crash inside zarr's ``append`` (metadata resized, chunk not yet written) leaves a trailing
    end at the fill value 0; such an entry and everything after it is not committed.

    Args:
        ends: the stored ``meta/episode_ends``.
        rows: the fewest rows any ``data/<key>`` array holds.
    """
    e = np.asarray(ends, dtype=np.int64).reshape(-1)
    ok = (np.diff(np.concatenate([[0], e])) > 0) & (e <= rows)
    k = int(np.argmin(ok)) if not ok.all() else e.size
    return e[:k]
