"""The on-disk dataset format both the writer (``collect``) and the reader (``train``) obey, in one place.

A dataset is a zarr store in Diffusion Policy's replay-buffer layout: ``data/<key>`` arrays
concatenated over time (N, ...), and ``meta/episode_ends`` (E,) int64, the exclusive end row of each
episode. An episode is committed when its end is written, which the writer does last; rows past the
last committed end are not part of the dataset, and readers ignore them.

:func:`check_store` is the one validation every reader and writer runs (``dataset info``,
``export``, ``train``): chunks present, ends increasing and within the data, widths that fit the
robot. Spine module: imports numpy and :mod:`dfmp.errors` only.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np

from dfmp.errors import DfmpError

FORMAT_VERSION = 1


class StoreError(DfmpError):
    """A dataset store is damaged or does not fit its robot; the message says what and where."""


WRITE_EVERY_CHUNK = {"array.write_empty_chunks": True}
"""zarr config every writer uses: a chunk equal to the fill value is written too, so a missing
chunk file always means damage (zarr would otherwise read it back as zeros)."""


def committed_ends(ends: np.ndarray, rows: int, where: str = "dataset") -> np.ndarray:
    """The committed ``episode_ends`` (E,), refusing a damaged list.

    The one torn state a crash can leave is a single trailing end at the fill value 0 (zarr's
    ``append`` resizes the metadata before it writes the chunk); it is dropped. Anything else —
    an end that does not increase, or one past the ``rows`` of data present — is damage and raises
    :class:`StoreError` with the offending entries.
    """
    e = np.asarray(ends, dtype=np.int64).reshape(-1)
    if e.size and e[-1] == 0:
        e = e[:-1]
    steps = np.diff(np.concatenate([[0], e]))
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0))
        raise StoreError(f"{where}: meta/episode_ends is not strictly increasing at entry {k} ({e[max(0, k - 2) : k + 2].tolist()}); the store is damaged")
    if e.size and e[-1] > rows:
        raise StoreError(f"{where}: meta/episode_ends[-1] = {int(e[-1])} lies past the {rows} rows of data; the store is damaged")
    return e


def _missing_chunk(array_dir: Path, rows: int | None) -> str | None:
    """The first chunk file of ``array_dir`` (format 2) that should exist for its first ``rows`` rows and does not."""
    try:
        meta = json.loads((array_dir / ".zarray").read_text())
    except (OSError, ValueError) as e:
        return f"{array_dir.name}/.zarray ({e})"
    shape, chunks = meta["shape"], meta["chunks"]
    sep = meta.get("dimension_separator") or "."
    extent = list(shape)
    if rows is not None and extent:
        extent[0] = min(extent[0], rows)
    if any(n == 0 for n in extent):
        return None
    counts = [-(-n // c) for n, c in zip(extent, chunks, strict=True)]
    for idx in itertools.product(*(range(c) for c in counts)) if counts else [()]:
        key = sep.join(map(str, idx)) if idx else "0"
        if not (array_dir / key).is_file():
            return key
    return None


def check_store(path: str | Path, root) -> np.ndarray:
    """Validate an opened zarr (format 2) dataset and return its committed ``episode_ends`` (E,).

    Refuses (:class:`StoreError`) a store whose ``data/`` or ``meta/episode_ends`` is missing, whose
    ends are damaged (:func:`committed_ends`), which misses a chunk file of a committed row
    (a deleted ``data/action/0.0`` would read as zeros), or whose ``action`` / ``robot_q`` widths
    do not fit the robot it names (``joint_names`` and ``n_arms`` attributes: D_a = n + n_arms).

    Args:
        path: the store's folder (chunk files are checked on disk).
        root: the store opened as a zarr group.
    """
    p = Path(path)
    if "data" not in root or "meta" not in root or "episode_ends" not in root["meta"]:
        raise StoreError(f"{p} lacks data/ or meta/episode_ends (Diffusion Policy replay layout)")
    data = root["data"]
    arrays = dict(data.arrays())
    rows = min((a.shape[0] for a in arrays.values()), default=0)
    missing = _missing_chunk(p / "meta" / "episode_ends", None)
    if missing:
        raise StoreError(f"{p}: chunk meta/episode_ends/{missing} is missing; the store is damaged")
    ends = committed_ends(np.asarray(root["meta"]["episode_ends"][...]), rows, str(p))
    n = int(ends[-1]) if ends.size else 0
    for k in sorted(arrays):
        missing = _missing_chunk(p / "data" / k, n)
        if missing:
            raise StoreError(f"{p}: chunk data/{k}/{missing} of a committed episode is missing (it would read as zeros); the store is damaged")
    attrs = dict(root.attrs)
    names, n_arms = attrs.get("joint_names"), attrs.get("n_arms")
    if isinstance(names, list) and names and isinstance(n_arms, int):
        want = {"action": len(names) + n_arms, "robot_q": len(names)}
        for k, d in want.items():
            if k in arrays and (arrays[k].ndim != 2 or arrays[k].shape[1] != d):
                raise StoreError(f"{p}: data/{k} has shape {arrays[k].shape[1:]}, but robot {attrs.get('robot')!r} "
                                 f"({len(names)} joints, {n_arms} gripper(s)) needs ({d},)")
    return ends
