"""Windows of T_p consecutive steps inside episodes, with edge padding, built from ``episode_ends``.

A sample is a start index s (global, may lie before its episode's start); its window is
``s, s+1, …, s+T_p-1`` clamped into ``[episode_start, episode_end - 1]``, which repeats the first or
last step at the edges. Starts run from ``start - (T_o - 1)`` to ``end - T_p + (T_a - 1)``, so the
first observation window is all first-frame, and the last window still executes T_a real actions
(Diffusion Policy's ``pad_before = T_o - 1``, ``pad_after = T_a - 1``).
"""

from __future__ import annotations

import numpy as np

from dfmp.train.errors import TrainError


class SequenceSampler:
    """Index windows (n, T_p) into a buffer for the selected ``episodes``.

    Args:
        episode_ends: (E,) exclusive ends of every episode in the buffer.
        episodes: indices of the episodes to draw from (a split).
        T_o, T_p, T_a: observation, predicted and executed steps.
    """

    def __init__(self, episode_ends: np.ndarray, episodes: np.ndarray, T_o: int, T_p: int, T_a: int) -> None:
        ends = np.asarray(episode_ends, dtype=np.int64)
        starts = np.concatenate([[0], ends[:-1]])
        episodes = np.asarray(episodes, dtype=np.int64)
        if episodes.size and (episodes.min() < 0 or episodes.max() >= len(ends)):
            raise TrainError(f"episode indices must be in [0, {len(ends)}), got {episodes.tolist()[:8]}")
        self.T_p = T_p
        rows = []
        for e in episodes:
            lo, hi = starts[e] - (T_o - 1), ends[e] - T_p + (T_a - 1)
            if hi < lo:
                continue
            s = np.arange(lo, hi + 1, dtype=np.int64)
            rows.append(np.stack([s, np.full_like(s, starts[e]), np.full_like(s, ends[e] - 1)], axis=1))
        self.table = np.concatenate(rows) if rows else np.zeros((0, 3), dtype=np.int64)
        self._offsets = np.arange(T_p, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.table)

    def windows(self, idx: np.ndarray) -> np.ndarray:
        """Sample indices (n,) -> global step indices (n, T_p), edge-padded inside each episode."""
        row = self.table[np.asarray(idx, dtype=np.int64)]
        steps = row[:, :1] + self._offsets[None, :]
        return np.clip(steps, row[:, 1:2], row[:, 2:3])
