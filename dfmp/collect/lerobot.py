"""dfmp zarr datasets <-> LeRobotDataset (format v3.0: parquet + mp4, ``meta/info.json``, episodes, stats).

Export (:func:`export_lerobot`) writes what LeRobot's own recorder writes, so ``LeRobotDataset(repo_id,
root=...)`` loads it: ``meta/info.json``, ``meta/tasks.parquet``, ``meta/stats.json`` and
``meta/episodes/chunk-*/file-*.parquet`` through the library's ``LeRobotDatasetMetadata`` (create /
save_episode_tasks / save_episode / update_video_info), the same frame columns (``timestamp``,
``frame_index``, ``episode_index``, ``index``, ``task_index``) in ``data/chunk-*/file-*.parquet`` with the
library's Hugging Face feature schema, one mp4 per camera and file in ``videos/<key>/chunk-*/file-*.mp4``
encoded with the library's codec options (``libsvtav1``, ``yuv420p``, GOP 2, CRF 30), episodes concatenated
into a file until it reaches the library's size limit (``data_files_size_in_mb`` / ``video_files_size_in_mb``),
episode statistics with the library's ``get_feature_stats``. Frames are encoded in one stream per file
instead of one file per episode that is then re-muxed (what ``LeRobotDataset.add_frame`` /
``save_episode`` do): the same files, a third of the CPU time.

Feature names (one table, both directions)::

    dfmp data/<key>        LeRobot feature                 notes
    state                  observation.state               names: joints, gripper(s), object state
    action                 action                          names: per arm joints + gripper
    images_<cam>           observation.images.<cam>        video, (H, W, 3)
    timestamp_ns           dfmp.timestamp_ns               int64: the raw stamps beside the fixed-fps
                                                           ``timestamp`` grid LeRobot keeps
    <other key>            dfmp.<key>                      robot_q, ee_pose, object_state: kept as is

``dfmp.*`` features are neither ``observation.*`` nor ``action``, so LeRobot policies do not take them as
inputs. The dataset's dfmp attributes (robot, task, joint names, control rate, sources) ride along in
``meta/info.json`` under ``"dfmp"``.

Import (:func:`import_lerobot`) reads any v3.0 dataset through the library (a dfmp export or a foreign
one such as ALOHA or Push-T): ``action`` -> ``action``, ``observation.state`` -> ``state``, every camera
(``observation.images.<cam>`` or ``observation.image``) -> ``images_<cam>`` (decoded in one pass per
video file, resized to ``image_hw`` if asked), other numeric ``observation.*`` and ``dfmp.*`` features
under their last name, and writes a replay-buffer zarr that ``dfmp train`` uses.

The ``lerobot`` library is an optional extra (``make setup-lerobot``; it pins an older torch, so it is
installed ``--no-deps``); this module imports it inside its functions only.

May import: ``dfmp``, ``dfmp.train`` data formats (``dfmp.train.data.replay``), ``lerobot``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dfmp.collect.errors import ExportError

log = logging.getLogger("dfmp.collect.lerobot")

INSTALL_HINT = "install it with `make setup-lerobot` (see README: LeRobot datasets)"
STATE, ACTION, IMAGES, EXTRA = "observation.state", "action", "observation.images.", "dfmp."
ATTRS_KEY = "dfmp"
CODEC = "libsvtav1"  # LeRobot's default software encoder
PIX_FMT = "yuv420p"
GOP, CRF = 2, 30  # LeRobot's defaults (a key frame every 2 frames: cheap random access)
_SKIP_ON_IMPORT = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def _lerobot() -> Any:
    """The ``lerobot.datasets`` modules used here, or an :class:`ExportError` that says how to install them."""
    try:
        from lerobot.datasets import compute_stats, lerobot_dataset, utils, video_utils
    except ImportError as exc:
        raise ExportError(f"the lerobot library is not installed ({exc}); {INSTALL_HINT}") from None
    return lerobot_dataset, utils, compute_stats, video_utils


def lerobot_key(key: str) -> str:
    """The LeRobot feature name of dfmp ``data/<key>`` (see the module's table)."""
    if key == "state":
        return STATE
    if key == "action":
        return ACTION
    if key.startswith("images_"):
        return IMAGES + key[len("images_") :]
    return EXTRA + key


def _names(attrs: dict, data: dict[str, np.ndarray]) -> dict[str, list[str] | None]:
    """Per-dimension names of the vector features, from the dataset's joint names where they fit."""
    joints = [str(j) for j in attrs.get("joint_names") or []]
    n_arms = int(attrs.get("n_arms") or 1)
    grippers = ["gripper"] if n_arms == 1 else [f"gripper_{a}" for a in range(n_arms)]
    out: dict[str, list[str] | None] = {}
    d_a = data["action"].shape[1]
    if joints and len(joints) + n_arms == d_a and len(joints) % n_arms == 0:
        per = len(joints) // n_arms
        out["action"] = [n for a in range(n_arms) for n in (*joints[a * per : (a + 1) * per], grippers[a])]
    else:
        out["action"] = [f"action_{i}" for i in range(d_a)]
    d_o = data["state"].shape[1]
    n_obj = d_o - len(joints) - n_arms
    if joints and n_obj >= 0:
        obj = data.get("object_state")
        obj_names = [f"object_{i}" for i in range(n_obj)] if obj is None or obj.shape[1] == n_obj else None
        out["state"] = [*joints, *grippers, *obj_names] if obj_names is not None else None
        if obj is not None:
            out["object_state"] = [f"object_{i}" for i in range(obj.shape[1])]
    if out.get("state") is None:
        out["state"] = [f"state_{i}" for i in range(d_o)]
    if "robot_q" in data and data["robot_q"].shape[1] == len(joints):
        out["robot_q"] = joints
    if "ee_pose" in data and data["ee_pose"].shape[1] % 7 == 0:
        k = data["ee_pose"].shape[1] // 7
        axes = ("x", "y", "z", "qw", "qx", "qy", "qz")
        out["ee_pose"] = [a if k == 1 else f"{a}_{f}" for f in range(k) for a in axes]
    return out


def features_for(data: dict[str, np.ndarray], attrs: dict) -> dict[str, dict]:
    """LeRobot feature specs ``{name: {"dtype", "shape", "names"}}`` for a dfmp dataset's arrays (N, ...)."""
    names = _names(attrs, data)
    feats: dict[str, dict] = {}
    for key in sorted(data, key=lambda k: (k != "state", k != "action", k)):
        arr = data[key]
        name = lerobot_key(key)
        if key.startswith("images_"):
            if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[-1] != 3:
                raise ExportError(f"data/{key} must be (N, H, W, 3) uint8 to become a video, got {arr.shape} {arr.dtype}")
            feats[name] = {"dtype": "video", "shape": tuple(arr.shape[1:]), "names": ["height", "width", "channels"]}
        elif arr.ndim == 1:
            feats[name] = {"dtype": str(arr.dtype), "shape": (1,), "names": None}
        elif arr.ndim == 2:
            feats[name] = {"dtype": str(arr.dtype), "shape": (arr.shape[1],), "names": names.get(key)}
        else:
            raise ExportError(f"data/{key} has shape {arr.shape}: only (N,), (N, D) and images are exported")
    return feats


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_lerobot` wrote: ``root`` (the dataset folder), episodes, frames, cameras, seconds."""

    root: Path
    episodes: int
    frames: int
    cameras: tuple[str, ...]
    seconds: float


class _VideoFiles:
    """One camera's ``videos/<key>/chunk-CCC/file-FFF.mp4``: episodes appended to one encoder stream,
    a new file when the current one would pass ``limit_mb`` (LeRobot's rule, estimated from bytes so far)."""

    def __init__(self, root: Path, key: str, meta: Any, video_utils: Any, utils: Any) -> None:
        self.root, self.key, self.meta, self.vu, self.utils = root, key, meta, video_utils, utils
        self.chunk = self.file = 0
        self.container: Any = None
        self.frames = 0  # frames in the current file
        self.bytes = 0

    def _open(self, hw: tuple[int, int]) -> None:
        import av

        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its configuration to stderr unless told errors only
        av.logging.set_level(av.logging.ERROR)  # and FFmpeg its "moving the moov atom" notes

        path = self.root / self.meta.video_path.format(video_key=self.key, chunk_index=self.chunk, file_index=self.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w", options={"movflags": "faststart"})
        options = self.vu._get_codec_options(CODEC, g=GOP, crf=CRF, preset=None)
        self.stream = self.container.add_stream(CODEC, self.meta.fps, options=options)
        self.stream.pix_fmt, self.stream.height, self.stream.width = PIX_FMT, hw[0], hw[1]
        self.frames = self.bytes = 0

    def close(self) -> None:
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
            self.container = None

    def add_episode(self, frames: np.ndarray) -> dict:
        """Encode (L, H, W, 3) uint8 frames; returns the episode's ``videos/<key>/*`` metadata."""
        import av

        limit = self.meta.video_files_size_in_mb * 1024 * 1024
        if self.container is not None and self.frames and self.bytes + self.bytes / self.frames * len(frames) >= limit:
            self.close()
            self.chunk, self.file = self.utils.update_chunk_file_indices(self.chunk, self.file, self.meta.chunks_size)
        if self.container is None:
            self._open(frames.shape[1:3])
        start = self.frames
        for img in frames:
            for packet in self.stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                self.bytes += packet.size
                self.container.mux(packet)
        self.frames += len(frames)
        fps = self.meta.fps
        return {f"videos/{self.key}/chunk_index": self.chunk, f"videos/{self.key}/file_index": self.file,
                f"videos/{self.key}/from_timestamp": start / fps, f"videos/{self.key}/to_timestamp": self.frames / fps}


class _DataFiles:
    """``data/chunk-CCC/file-FFF.parquet``: episodes' frame rows with the library's schema and size rule."""

    def __init__(self, root: Path, meta: Any, schema: Any, utils: Any) -> None:
        self.root, self.meta, self.schema, self.utils = root, meta, schema, utils
        self.chunk = self.file = 0
        self.writer: Any = None
        self.path: Path | None = None
        self.rows = 0  # rows in the current file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def add_episode(self, columns: dict[str, Any], n: int) -> dict:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self.writer is not None and self.path is not None:
            size_mb = self.path.stat().st_size / (1024 * 1024)
            if size_mb + size_mb / max(1, self.rows) * n >= self.meta.data_files_size_in_mb:
                self.close()
                self.chunk, self.file = self.utils.update_chunk_file_indices(self.chunk, self.file, self.meta.chunks_size)
        if self.writer is None:
            self.path = self.root / self.meta.data_path.format(chunk_index=self.chunk, file_index=self.file)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(self.path, schema=self.schema, compression="snappy", use_dictionary=True)
            self.rows = 0
        table = pa.Table.from_arrays([columns[f.name] for f in self.schema], schema=self.schema)
        self.writer.write_table(table)
        self.rows += n
        return {"data/chunk_index": self.chunk, "data/file_index": self.file}


def _column(arr: np.ndarray, feature: dict) -> Any:
    """A numpy column (L,) or (L, D) as the arrow type of the feature's Hugging Face ``Value``/``List``."""
    import pyarrow as pa

    if tuple(feature["shape"]) == (1,):
        return pa.array(arr.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(arr).reshape(-1)), arr.shape[1])


def _image_stats(frames: np.ndarray, compute_stats: Any) -> dict:
    """Per-channel stats of an episode's frames (L, H, W, 3) uint8, sampled and scaled as LeRobot does."""
    idx = compute_stats.sample_indices(len(frames))
    imgs = np.stack([compute_stats.auto_downsample_height_width(frames[i].transpose(2, 0, 1)) for i in idx])
    st = compute_stats.get_feature_stats(imgs, axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in st.items()}


def export_lerobot(
    dataset: str | Path,
    out: str | Path,
    repo_id: str | None = None,
    task: str | None = None,
    progress: Any = None,
) -> ExportReport:
    """Write the zarr ``dataset`` as a LeRobotDataset v3.0 in the new folder ``out``.

    Args:
        dataset: a dfmp zarr store (replay layout, ``control_hz`` a whole number of Hz).
        out: the dataset root to create (must not exist; written beside it and renamed when complete).
        repo_id: the LeRobot repo id (default ``dfmp/<folder name>``); only a name for a local root.
        task: the task string of every episode (default the dataset's ``task`` attribute).
        progress: called with 1 after every episode.
    """
    from dfmp.train.data.replay import DatasetError, load_replay

    lerobot_dataset, utils, compute_stats, video_utils = _lerobot()
    t0 = time.perf_counter()
    out = Path(out)
    if out.exists():
        raise ExportError(f"{out} already exists; choose a new folder for the LeRobot dataset")
    try:
        buf = load_replay(dataset)
    except DatasetError as exc:
        raise ExportError(str(exc)) from None
    for key in ("state", "action"):
        buf.require(key)
    attrs = dict(buf.attrs)
    hz = float(attrs.get("control_hz") or 0)
    if hz <= 0 or abs(hz - round(hz)) > 1e-6:
        raise ExportError(f"LeRobot needs a whole number of frames per second; {dataset} has control_hz={attrs.get('control_hz')}")
    fps = int(round(hz))
    task = task or str(attrs.get("task") or "dfmp")
    features = features_for(buf.data, attrs)
    repo_id = repo_id or f"dfmp/{out.name}"
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    meta = lerobot_dataset.LeRobotDatasetMetadata.create(repo_id=repo_id, fps=fps, features=features, robot_type=attrs.get("robot"), root=tmp, use_videos=True)
    meta.info[ATTRS_KEY] = json.loads(json.dumps(attrs, default=str))
    all_features = meta.features  # with LeRobot's default frame columns
    hf = utils.get_hf_features_from_features(all_features)
    data_files = _DataFiles(tmp, meta, hf.arrow_schema, utils)
    videos = {lerobot_key(k): _VideoFiles(tmp, lerobot_key(k), meta, video_utils, utils) for k in buf.data if k.startswith("images_")}
    meta.save_episode_tasks([task])
    task_index = meta.get_task_index(task)
    # cameras encode, and their statistics are computed, on threads (PyAV and numpy release the GIL)
    pool = ThreadPoolExecutor(max_workers=max(1, 2 * len(videos)))
    try:
        for ep, (s, e) in enumerate(zip(buf.episode_starts, buf.episode_ends, strict=True)):
            n = int(e - s)
            cols = {lerobot_key(k): v[s:e] for k, v in buf.data.items() if not k.startswith("images_")}
            cols.update({"timestamp": (np.arange(n) / fps).astype(np.float32), "frame_index": np.arange(n, dtype=np.int64),
                         "episode_index": np.full(n, ep, np.int64), "index": np.arange(s, e, dtype=np.int64),
                         "task_index": np.full(n, task_index, np.int64)})
            stats = compute_stats.compute_episode_stats(cols, all_features)
            ep_meta = data_files.add_episode({k: _column(v, all_features[k]) for k, v in cols.items()}, n)
            ep_meta.update({"dataset_from_index": int(s), "dataset_to_index": int(e)})
            frames = {key: buf.data["images_" + key[len(IMAGES) :]][s:e] for key in videos}
            jobs = {key: pool.submit(vf.add_episode, frames[key]) for key, vf in videos.items()}
            image_stats = {key: pool.submit(_image_stats, frames[key], compute_stats) for key in videos}
            for key in videos:
                ep_meta.update(jobs[key].result())
                stats[key] = image_stats[key].result()
            meta.save_episode(ep, n, [task], stats, ep_meta)
            if progress is not None:
                progress(1)
    finally:
        pool.shutdown()
        data_files.close()
        for vf in videos.values():
            vf.close()
        meta._close_writer()  # flush the buffered episode metadata (what LeRobotDataset.finalize does)
    meta.update_video_info()
    utils.write_info(meta.info, tmp)
    tmp.rename(out)
    cams = tuple(k[len(IMAGES) :] for k in videos)
    return ExportReport(out, buf.n_episodes, buf.n_steps, cams, time.perf_counter() - t0)


@dataclass(frozen=True)
class ImportReport:
    """What :func:`import_lerobot` wrote: the zarr ``path``, episodes, steps, the keys written, features skipped."""

    path: Path
    episodes: int
    steps: int
    keys: tuple[str, ...]
    skipped: tuple[str, ...] = ()
    seconds: float = 0.0
    attrs: dict = field(default_factory=dict)


def _dfmp_key(name: str) -> str | None:
    """The dfmp ``data/<key>`` of a LeRobot feature (None: not imported)."""
    if name == STATE:
        return "state"
    if name == ACTION:
        return "action"
    if name.startswith(IMAGES):
        return "images_" + name[len(IMAGES) :]
    if name == "observation.image":
        return "images_image"
    if name.startswith(EXTRA):
        return name[len(EXTRA) :]
    if name.startswith("observation."):
        return name[len("observation.") :].replace(".", "_")
    return None


def _decode_video(path: Path, fps: int, hw: tuple[int, int] | None, put: Any) -> None:
    """Decode every frame of a video file once; ``put(frame_number, img)`` gets each as (H, W, 3) uint8, its
    number round(t · fps) (so no file's frames are held in memory at once)."""
    import av
    import cv2

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        for frame in container.decode(stream):
            img = frame.to_ndarray(format="rgb24")
            if hw is not None and img.shape[:2] != hw:
                img = cv2.resize(img, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
            put(int(round(frame.time * fps)), img)


def import_lerobot(
    root: str | Path,
    out: str | Path,
    repo_id: str | None = None,
    image_hw: tuple[int, int] | None = None,
    progress: Any = None,
) -> ImportReport:
    """Turn the LeRobotDataset (v3.0) at ``root`` into a dfmp zarr dataset at ``out`` (overwritten).

    Args:
        root: the dataset's local root (holds ``meta/info.json``).
        out: the zarr store to write.
        repo_id: the dataset's repo id (default ``local/<folder name>``; only a label for a local root).
        image_hw: resize camera frames to (H, W) [px]; None keeps their size.
        progress: called with 1 after every video file decoded.
    """
    from dfmp.train.data.replay import ReplayBuffer, write_replay

    lerobot_dataset, _, _, _ = _lerobot()
    t0 = time.perf_counter()
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise ExportError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    info = json.loads((root / "meta" / "info.json").read_text())
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise ExportError(f"{root} is LeRobot format {info.get('codebase_version')}; only v3.0 is read (convert it with lerobot's own script first)")
    try:
        ds = lerobot_dataset.LeRobotDataset(repo_id or f"local/{root.name}", root=root)
    except Exception as exc:  # the library raises many types for a broken dataset
        raise ExportError(f"lerobot could not load {root}: {exc}") from None
    feats = ds.meta.features
    if ACTION not in feats or STATE not in feats:
        raise ExportError(f"{root} needs 'action' and '{STATE}' features to train on; it has {sorted(feats)}")
    fps = int(ds.meta.fps)
    table = ds.hf_dataset.with_format("arrow")[:]  # columnar: a row-wise read costs ~100x more
    order = np.argsort(_arrow_numpy(table["index"]), kind="stable")
    ep_index = _arrow_numpy(table["episode_index"])[order]
    episodes = ds.meta.episodes.to_pandas()
    ep_ids = [int(i) for i in episodes["episode_index"]]
    lengths = {int(i): int(n) for i, n in zip(ep_ids, episodes["length"], strict=True)}
    starts = {int(i): int(a) for i, a in zip(ep_ids, episodes["dataset_from_index"], strict=True)}
    for i in ep_ids:
        if int((ep_index == i).sum()) != lengths[i]:
            raise ExportError(f"{root}: episode {i} has {int((ep_index == i).sum())} frames in data/, its metadata says {lengths[i]}")
    data: dict[str, np.ndarray] = {}
    skipped: list[str] = []
    for name, ft in feats.items():
        key = _dfmp_key(name)
        if ft["dtype"] in ("video", "image") or name in _SKIP_ON_IMPORT:
            continue
        if key is None or ft["dtype"] not in ("float32", "float64", "int64", "int32", "bool"):
            skipped.append(name)
            continue
        col = _arrow_numpy(table[name])[order]
        data[key] = col.astype(np.float32) if key in ("state", "action") or col.dtype == np.float64 else col
    if "timestamp_ns" not in data:  # keep a stamp column: LeRobot's per-episode grid, in ns
        data["timestamp_ns"] = np.round(_arrow_numpy(table["timestamp"])[order].astype(np.float64) * 1e9).astype(np.int64)
    n = len(order)
    for name, ft in feats.items():
        if ft["dtype"] == "image":
            data[_dfmp_key(name) or name] = _image_column(ds.hf_dataset, name, order, image_hw)
        if ft["dtype"] != "video":
            continue
        h, w = image_hw or (int(ft["shape"][0]), int(ft["shape"][1]))
        arr = np.zeros((n, h, w, 3), np.uint8)
        by_file: dict[tuple[int, int], list[int]] = {}
        for row in range(len(ep_ids)):
            by_file.setdefault((int(episodes[f"videos/{name}/chunk_index"].iloc[row]), int(episodes[f"videos/{name}/file_index"].iloc[row])), []).append(row)
        for (chunk, file), rows in sorted(by_file.items()):
            where: dict[int, int] = {}  # frame number in the file -> row of the dataset
            for row in rows:
                i = ep_ids[row]
                first = int(round(float(episodes[f"videos/{name}/from_timestamp"].iloc[row]) * fps))
                where.update({first + k: starts[i] + k for k in range(lengths[i])})
            filled = np.zeros(n, bool)

            def put(num: int, img: np.ndarray, arr=arr, where=where, filled=filled) -> None:
                r = where.get(num)
                if r is not None:
                    arr[r] = img
                    filled[r] = True

            _decode_video(root / ds.meta.video_path.format(video_key=name, chunk_index=chunk, file_index=file), fps, image_hw, put)
            missing = [r for r in where.values() if not filled[r]]
            if missing:
                raise ExportError(f"{root}: {name} chunk {chunk} file {file} lacks the frames of {len(missing)} rows (first: row {missing[0]})")
            if progress is not None:
                progress(1)
        data[_dfmp_key(name) or name] = arr
    ends = np.cumsum([lengths[i] for i in ep_ids]).astype(np.int64)
    if [starts[i] for i in ep_ids] != [0, *ends[:-1].tolist()]:
        raise ExportError(f"{root}: episodes are not stored back to back in index order")
    attrs = dict(info.get(ATTRS_KEY) or {})
    attrs.setdefault("robot", info.get("robot_type"))
    tasks = list(ds.meta.tasks.index) if ds.meta.tasks is not None else []
    attrs.setdefault("task", tasks[0] if len(tasks) == 1 else tasks)
    attrs.setdefault("action_space", "joint")
    attrs.setdefault("joint_names", [])
    attrs["control_hz"] = float(fps)
    attrs["obs_keys"] = sorted(k for k in data if k not in ("action", "timestamp_ns"))
    attrs["imported_from"] = {"format": "lerobot", "codebase_version": info.get("codebase_version"), "repo_id": ds.repo_id, "root": str(root)}
    write_replay(out, ReplayBuffer(data, ends, attrs))
    return ImportReport(Path(out), len(ends), int(ends[-1]), tuple(sorted(data)), tuple(skipped), time.perf_counter() - t0, attrs)


def _arrow_numpy(col: Any) -> np.ndarray:
    """An arrow column of scalars (N,) or fixed-size lists (N, D) as a numpy array."""
    import pyarrow as pa

    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if pa.types.is_fixed_size_list(arr.type):
        return np.asarray(arr.flatten().to_numpy(zero_copy_only=False)).reshape(len(arr), arr.type.list_size)
    if pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        return np.stack([np.asarray(v) for v in arr.to_pylist()])
    return np.asarray(arr.to_numpy(zero_copy_only=False))


def _image_column(hf: Any, name: str, order: np.ndarray, hw: tuple[int, int] | None) -> np.ndarray:
    """An ``image`` feature (PNG bytes in the parquet) as (N, H, W, 3) uint8."""
    import cv2

    imgs = [np.asarray(hf[int(i)][name]) for i in order]
    out = []
    for img in imgs:
        img = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=-1)
        img = img.transpose(1, 2, 0) if img.shape[0] in (1, 3) and img.shape[-1] not in (1, 3) else img
        img = (img * 255).round().astype(np.uint8) if img.dtype != np.uint8 else img
        if hw is not None and img.shape[:2] != hw:
            img = cv2.resize(img, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
        out.append(img)
    return np.stack(out)
