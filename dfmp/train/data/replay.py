"""Read and write the Diffusion Policy replay-buffer layout in zarr (format 2).

Layout: ``data/<key>`` arrays concatenated over time (N, ...), ``meta/episode_ends`` (E,) int64 with
the exclusive end index of every episode (the last equals N), root attributes such as
``{"format_version": 1, "robot": "ur5", "task": ..., "action_space": "joint", "control_hz": 30}``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dfmp.replay_format import WRITE_EVERY_CHUNK, StoreError, check_store
from dfmp.train.errors import TrainError

FORMAT_VERSION = 1


class DatasetError(TrainError):
    """A dataset is missing, malformed, or lacks a key the training needs."""


@dataclass(frozen=True)
class ReplayBuffer:
    """An in-memory replay buffer: ``data[key]`` (N, ...) arrays, ``episode_ends`` (E,) int64, ``attrs``."""

    data: dict[str, np.ndarray]
    episode_ends: np.ndarray
    attrs: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        ends = np.asarray(self.episode_ends, dtype=np.int64)
        object.__setattr__(self, "episode_ends", ends)
        if ends.ndim != 1 or len(ends) == 0:
            raise DatasetError(f"episode_ends must be a non-empty 1-D array, got shape {ends.shape}")
        if np.any(np.diff(np.concatenate([[0], ends])) <= 0):
            raise DatasetError(f"episode_ends must be strictly increasing and positive, got {ends[:8].tolist()}...")
        n = int(ends[-1])
        for key, arr in self.data.items():
            if arr.shape[0] != n:
                raise DatasetError(f"data/{key} has {arr.shape[0]} rows but episode_ends[-1] = {n}")

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1])

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    def require(self, key: str) -> np.ndarray:
        if key not in self.data:
            raise DatasetError(f"dataset has no data/{key}; keys present: {sorted(self.data)}")
        return self.data[key]

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names with an ``images_<cam>`` array."""
        return tuple(sorted(k[len("images_") :] for k in self.data if k.startswith("images_")))


def load_replay(path: str | Path, keys: tuple[str, ...] | None = None) -> ReplayBuffer:
    """Read a zarr replay buffer fully into memory (only ``keys`` of ``data/`` if given).

    The store is validated first (:func:`dfmp.replay_format.check_store`): a damaged one is refused
    with the reason, never read as zeros or cut short silently.
    """
    import zarr

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"dataset {str(path)!r} does not exist")
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as exc:  # zarr raises several types for a non-store
        raise DatasetError(f"{str(path)!r} is not a zarr store: {exc}") from exc
    try:
        ends = check_store(path, root)  # chunks present, ends increasing and within the data, widths fit the robot
    except StoreError as exc:
        raise DatasetError(str(exc)) from None
    data_group = root["data"]
    names = sorted(data_group.array_keys())
    if keys is not None:
        missing = [k for k in keys if k not in names]
        if missing:
            raise DatasetError(f"dataset {str(path)!r} has no data/{missing[0]}; keys present: {names}")
        names = list(keys)
    # rows past the last committed episode (a writer that crashed mid-append) are not part of the dataset
    if len(ends) == 0:
        raise DatasetError(f"dataset {str(path)!r} holds no committed episode")
    n = int(ends[-1])
    data = {k: np.asarray(data_group[k][:n]) for k in names}
    return ReplayBuffer(data, ends, dict(root.attrs))


def write_replay(path: str | Path, buffer: ReplayBuffer) -> Path:
    """Write ``buffer`` as a zarr format-2 store at ``path`` (overwritten). Returns the path."""
    import zarr

    path = Path(path)
    with zarr.config.set(WRITE_EVERY_CHUNK):  # a missing chunk file then always means damage
        return _write(path, buffer)


def _write(path: Path, buffer: ReplayBuffer) -> Path:
    import zarr

    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    data = root.require_group("data")
    for key, arr in buffer.data.items():
        chunks = (max(1, min(len(arr), 64 if arr.ndim >= 3 else 8192)), *arr.shape[1:])
        data.create_array(key, data=np.ascontiguousarray(arr), chunks=chunks)
    meta = root.require_group("meta")
    meta.create_array("episode_ends", data=buffer.episode_ends.astype(np.int64))
    root.attrs.update({"format_version": FORMAT_VERSION, **buffer.attrs})
    return path
