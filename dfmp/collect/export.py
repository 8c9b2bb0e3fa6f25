"""Episodes (MCAP) -> one zarr store in the Diffusion Policy replay-buffer layout (zarr format 2).

Layout::

    /data/action        (N, D_a) float32   per arm [joint targets [rad], gripper], arms concatenated
                                           (``RobotSpec.join_action``'s layout; arms split equally);
                                           with ``action_space="ee"`` per arm [TCP xyz [m], wxyz,
                                           gripper] of those joint targets (``Kinematics.ee_actions``)
    /data/state         (N, D_o) float32   robot q + gripper [+ task object state]
    /data/robot_q       (N, n)   float32   robot joint positions [rad]
    /data/ee_pose       (N, 7k)  float32   end-effector poses xyz [m] + wxyz (if recorded)
    /data/timestamp_ns  (N,)     int64     the resampled tick times [ns]
    /data/images_<cam>  (N, H, W, 3) uint8 (if cameras are exported)
    /meta/episode_ends  (E,)     int64     one past the last row of each episode
    attrs: format_version, robot, task, action_space, control_hz, obs_keys, ...

Resampling: ticks ``t_k = t_0 + k/control_hz`` from the first time every needed stream has a
sample to the last time state and action both have one; each key takes its latest sample at or
before ``t_k + hold_tolerance_s`` (zero-order hold; the tolerance, 2 ms by default, absorbs
stamp jitter such as lock-step stamps on the 2 ms physics grid).

Atomic episodes: data rows are appended first and ``meta/episode_ends`` last, so a crash leaves
at most rows past ``episode_ends[-1]``, which readers ignore and the next writer truncates. zarr's
``append`` resizes an array's metadata before it writes the chunk, so a crash inside the commit
itself leaves a single trailing end at the fill value 0, which is dropped. Any other irregular
``episode_ends`` (not increasing, past the rows present), a missing chunk file of a committed row, or
widths that do not fit the robot is damage: every reader and this writer refuse the store with the
reason (:func:`dfmp.replay_format.check_store`) and never "repair" it by dropping committed episodes.
Every chunk is written, even one equal to the fill value, so a missing chunk file is always damage.

Provenance: ``attrs["episode_sources"]`` holds one entry per episode, ``{"name", "size",
"sha256"}`` of the MCAP file it came from (None when appended without one); an entry is written
just before its episode's commit and entries past the committed episodes are dropped on reopen.
:func:`export_episodes` skips files whose hash is already there, so a re-run after a failure
adds only what is missing, and skips partial episodes (recovered or without an end record)
unless asked to include them.
"""

from __future__ import annotations

import functools
import hashlib
import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dfmp.clock import NS_PER_S
from dfmp.collect.episode import Episode, read_episode
from dfmp.collect.errors import ExportError
from dfmp.collect.mcap_schemas import Stream
from dfmp.messages import ACTION_SPACE_NAMES
from dfmp.replay_format import WRITE_EVERY_CHUNK, StoreError, check_store, committed_ends

FORMAT_VERSION = 1
IMAGE_PREFIX = "images_"
SOURCES_ATTR = "episode_sources"

log = logging.getLogger("dfmp.collect.export")


@dataclass(frozen=True)
class ExportConfig:
    """Attributes:
    control_hz: resampling rate [Hz].
    image_hw: (H, W) images are resized to [px]; None = do not export images.
    cameras: camera names to export (None = all recorded).
    action_source: ``command`` (what the robot was told), ``leader``, or ``auto`` (command if recorded).
    hold_tolerance_s: a sample stamped up to this much after a tick still counts as "at" the tick
        (lock-step stamps sit on the 2 ms physics grid, up to 1 ms off the ideal tick) [s].
    action_space: ``joint`` (the commanded joint targets) or ``ee`` (the TCP pose each of them reaches,
        by the robot's forward kinematics, per arm; a policy trained on it deploys through IK per arm).
    """

    control_hz: float = 30.0
    image_hw: tuple[int, int] | None = (96, 96)
    cameras: tuple[str, ...] | None = None
    action_source: str = "auto"
    hold_tolerance_s: float = 0.002
    action_space: str = "joint"

    def __post_init__(self) -> None:
        if self.action_space not in ACTION_SPACE_NAMES:
            raise ExportError(f"action_space must be one of {', '.join(ACTION_SPACE_NAMES)}; got {self.action_space!r}")
        if not self.control_hz > 0:
            raise ExportError(f"control_hz must be > 0, got {self.control_hz}")
        if self.action_source not in ("auto", "command", "leader"):
            raise ExportError(f"action_source must be auto, command or leader; got {self.action_source!r}")
        if not 0 <= self.hold_tolerance_s < 0.5 / self.control_hz:
            raise ExportError(f"hold_tolerance_s must be in [0, half a tick), got {self.hold_tolerance_s}")
        if self.image_hw is not None and (len(self.image_hw) != 2 or min(self.image_hw) <= 0):
            raise ExportError(f"image_hw must be (H, W) > 0, got {self.image_hw}")


def _hold(stamps: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """Index of the latest sample at or before each tick (stamps sorted ascending)."""
    return np.searchsorted(stamps, ticks, side="right") - 1


def _sorted(msgs: list) -> tuple[np.ndarray, list]:
    order = sorted(range(len(msgs)), key=lambda i: msgs[i].stamp_ns)
    return np.array([msgs[i].stamp_ns for i in order], dtype=np.int64), [msgs[i] for i in order]


def episode_arrays(ep: Episode, config: ExportConfig = ExportConfig()) -> dict[str, np.ndarray]:
    """Resample one episode to ``config.control_hz``: {key: (N, ...)} as described in the module doc."""
    states = ep.streams.get(Stream.STATE, [])
    src = config.action_source
    if src == "auto":
        src = "command" if ep.streams.get(Stream.COMMAND) else "leader"
    actions = ep.streams.get(Stream.COMMAND if src == "command" else Stream.LEADER, [])
    if not states or not actions:
        raise ExportError(f"{ep.path}: needs state and {src} messages, has {len(states)} and {len(actions)}")
    ts, states = _sorted(states)
    ta, actions = _sorted(actions)
    held = {"ee": ep.streams.get(Stream.EE_POSE, []), "obj": ep.streams.get(Stream.OBJECTS, [])}
    cams = {}
    if config.image_hw is not None:
        names = sorted(ep.cameras) if config.cameras is None else list(config.cameras)
        missing = [c for c in names if c not in ep.cameras]
        if missing:
            raise ExportError(f"{ep.path}: no frames from camera(s) {missing}; recorded: {sorted(ep.cameras)}")
        cams = {c: _sorted(ep.cameras[c]) for c in names}
    starts = [ts[0], ta[0]] + [s[0] for s, _ in cams.values()]  # the first tick every stream has reached
    sorted_held = {k: _sorted(v) for k, v in held.items() if v}
    starts += [s[0] for s, _ in sorted_held.values()]
    t0, t1 = max(starts), min(ts[-1], ta[-1])
    if t1 < t0:
        raise ExportError(f"{ep.path}: streams do not overlap in time")
    dt_ns = NS_PER_S / config.control_hz
    tol = int(config.hold_tolerance_s * NS_PER_S)
    # offsets from t0 in float, then int64: wall-clock stamps (~1.8e18 ns) would lose 256 ns in float64
    ticks = int(t0) + np.round(np.arange(int((t1 + tol - t0) // dt_ns) + 1) * dt_ns).astype(np.int64)
    look = ticks + tol
    si, ai = _hold(ts, look), _hold(ta, look)
    q = np.stack([states[i].position for i in si]).astype(np.float32)
    g = np.stack([states[i].gripper for i in si]).astype(np.float32)
    act = join_per_arm(np.stack([actions[i].position for i in ai]), np.stack([actions[i].gripper for i in ai]))
    if config.action_space == "ee":
        act = _kinematics(ep.metadata.robot).ee_actions(act)
    act = act.astype(np.float32)
    parts = [q, g]
    out: dict[str, np.ndarray] = {"action": act, "robot_q": q, "timestamp_ns": ticks}
    if "ee" in sorted_held:
        s, m = sorted_held["ee"]
        out["ee_pose"] = np.stack([m[i].pose.reshape(-1) for i in _hold(s, look)]).astype(np.float32)
    if "obj" in sorted_held:
        s, m = sorted_held["obj"]
        obj = np.stack([m[i].position for i in _hold(s, look)]).astype(np.float32)
        parts.append(obj)
        out["object_state"] = obj
    out["state"] = np.concatenate(parts, axis=1)
    for c, (s, frames) in cams.items():
        out[IMAGE_PREFIX + c] = _images([frames[i] for i in _hold(s, look)], config.image_hw)
    for k, v in out.items():  # a dataset never holds a non-finite row
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            rows = np.flatnonzero(~np.isfinite(v.reshape(v.shape[0], -1)).all(axis=1))
            raise ExportError(f"{ep.path}: data/{k} would hold non-finite values in {rows.size} row(s), first {rows[:5].tolist()} "
                              "(a recording from before commands were stored as the safety layer passed them?); not exported")
    return out


def rejected_commands(ep: Episode) -> int:
    """Commands the robot's safety layer refused during the episode (its end record's count)."""
    try:
        return int(ep.end.get("rejected_commands", 0))
    except ValueError:
        return 0


def provenance(source: dict, ep: Episode) -> dict:
    """An episode's provenance entry: its file's :func:`episode_source` plus ``rejected_commands``
    when the robot's safety layer refused any (the episode is then flagged in ``dataset info``)."""
    n = rejected_commands(ep)
    return {**source, "rejected_commands": n} if n else dict(source)


def append_episode(writer: DatasetWriter, path: str | Path, config: ExportConfig) -> int:
    """Read, resample and append one episode file with its :func:`provenance`; returns its index."""
    ep = read_episode(path, cameras=config.image_hw is not None)
    return writer.append(episode_arrays(ep, config), source=provenance(episode_source(path), ep))


@functools.lru_cache(maxsize=4)
def _kinematics(robot: str):
    from dfmp.robots.kinematics import Kinematics
    from dfmp.robots.spec import get_robot_spec

    return Kinematics(get_robot_spec(robot))


def join_per_arm(q: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(N, n) joints + (N, g) grippers -> (N, n + g) as [q_arm0, g_arm0, q_arm1, g_arm1, ...].

    The joints are split equally between the g arms (every registered multi-arm robot has equal arms).
    """
    g = gripper.shape[1]
    if g <= 1:
        return np.concatenate([q, gripper], axis=1)
    if q.shape[1] % g:
        raise ExportError(f"{q.shape[1]} joints do not split equally between {g} arms")
    per = q.shape[1] // g
    return np.concatenate([x for k in range(g) for x in (q[:, k * per : (k + 1) * per], gripper[:, k : k + 1])], axis=1)


def _decode_rgb(frame, hw: tuple[int, int]) -> np.ndarray:
    """Decode a frame to (H, W, 3) RGB at ``hw``; JPEGs decode at 1/2, 1/4 or 1/8 scale when that is still >= hw."""
    import cv2

    h, w = hw
    if frame.encoding == "jpeg" and frame.width and frame.height:
        flag = cv2.IMREAD_COLOR
        for k, f in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2)):
            if frame.width // k >= w and frame.height // k >= h:
                flag = f
                break
        bgr = cv2.imdecode(np.frombuffer(frame.data, np.uint8), flag)
        if bgr is None:
            raise ExportError(f"camera {frame.camera!r}: frame {frame.seq} does not decode")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    else:
        rgb = frame.to_rgb()
    return rgb if rgb.shape[:2] == (h, w) else cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)


def _images(frames: list, hw: tuple[int, int]) -> np.ndarray:
    h, w = hw
    out = np.empty((len(frames), h, w, 3), np.uint8)
    last_id, img = None, None
    for k, f in enumerate(frames):
        if id(f) != last_id:  # a held frame repeats only consecutively
            img, last_id = _decode_rgb(f, hw), id(f)
        out[k] = img
    return out


def episode_source(path: str | Path) -> dict:
    """Provenance of an episode file: ``{"name", "size" [bytes], "sha256"}`` (hex digest of its bytes)."""
    p = Path(path)
    with open(p, "rb") as f:
        digest = hashlib.file_digest(f, "sha256").hexdigest()
    return {"name": p.name, "size": p.stat().st_size, "sha256": digest}


@dataclass(frozen=True)
class RepairReport:
    """What reopening a store dropped: uncommitted ``episode_ends`` entries and data rows."""

    ends_dropped: int = 0
    rows_dropped: int = 0


class DatasetWriter:
    """Appends episodes to a zarr (format 2) store, each committed atomically.

    Args:
        path: the ``.zarr`` directory (created if missing; reopened to add episodes).
        attrs: root attributes for a new store (robot, task, control_hz, ...); on reopen the
            robot, task, control_hz and action_space must match.
        lock: the :class:`dfmp.lock.WriterLock` the caller already holds on ``path`` (default:
            take one; a second writer is refused with a message naming the holder).
    """

    def __init__(self, path: str | Path, attrs: dict, lock=None) -> None:
        import zarr

        from dfmp.lock import WriterLock

        self.path = Path(path)
        exists = (self.path / ".zgroup").exists()
        if self.path.exists() and not self.path.is_dir():
            raise ExportError(f"{self.path} is a file, not a dataset folder")
        if self.path.is_dir() and not exists and any(self.path.iterdir()):
            raise ExportError(f"{self.path} is a folder that is not a dfmp dataset; choose a new --out")
        self._lock = lock if lock is not None else WriterLock(self.path, "dataset")
        try:
            with zarr.config.set(WRITE_EVERY_CHUNK):
                self._open(attrs, exists)
        except BaseException:
            if lock is None:
                self._lock.release()
            raise

    def _open(self, attrs: dict, exists: bool) -> None:
        import zarr

        self.root = zarr.open_group(str(self.path), mode="a", zarr_format=2)
        if exists:
            try:
                check_store(self.path, self.root)
            except StoreError as e:
                raise ExportError(f"{e}; nothing was written (export never deletes committed episodes)") from None
            old = dict(self.root.attrs)
            for k in ("robot", "task", "control_hz", "action_space"):
                if k in attrs and k in old and old[k] != attrs[k]:
                    raise ExportError(f"{self.path} holds {k}={old[k]!r}; cannot add episodes with {k}={attrs[k]!r}")
        else:
            self.root.attrs.update({"format_version": FORMAT_VERSION, "action_space": "joint", **attrs})
        self.data = self.root.require_group("data")
        meta = self.root.require_group("meta")
        if "episode_ends" not in meta:
            meta.create_array("episode_ends", shape=(0,), chunks=(4096,), dtype="int64")
        self.episode_ends = meta["episode_ends"]
        self._repair()

    def _commit(self, end: int) -> None:
        """Append one episode end [rows]: the step that makes an episode part of the dataset."""
        self.episode_ends.append(np.array([end], dtype=np.int64))

    def check_images(self, cameras: Iterable[str], image_hw: tuple[int, int] | None) -> None:
        """Refuse, before anything is recorded, a collect whose images would not fit the store.

        ``cameras`` exported at ``image_hw`` (H, W) [px] (None: no images) must give exactly the
        ``images_<cam>`` keys and (H, W, 3) shapes the committed episodes have.
        """
        if not self.n_episodes:
            return
        have = {k: tuple(a.shape[1:]) for k, a in self.data.arrays() if k.startswith(IMAGE_PREFIX)}
        want = {IMAGE_PREFIX + c: (*image_hw, 3) for c in cameras} if image_hw is not None else {}
        if have != want:
            def fmt(d: dict) -> str:
                return ", ".join(f"{k[len(IMAGE_PREFIX):]} {v[0]}x{v[1]}" for k, v in sorted(d.items())) or "no cameras"

            raise ExportError(f"{self.path} holds images of {fmt(have)}; this collect would record {fmt(want)}: "
                              "pass the same --cameras and --image-size, or choose another --out")

    def close(self) -> None:
        """Give up the writer lock (the store stays as committed)."""
        self._lock.release()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def n_steps(self) -> int:
        e = self.episode_ends
        return int(e[e.shape[0] - 1]) if e.shape[0] else 0

    @property
    def n_episodes(self) -> int:
        return int(self.episode_ends.shape[0])

    @property
    def sources(self) -> list[dict | None]:
        """One provenance entry per committed episode (see the module docstring)."""
        return list(self.root.attrs.get(SOURCES_ATTR, []))[: self.n_episodes]

    def _repair(self) -> None:
        """Make the store exactly its committed episodes again after a crash.

        Drops trailing ``episode_ends`` entries a torn commit left (not strictly increasing, or
        past the rows present), then data rows past the last committed end, then provenance
        entries past the committed episodes. Committed episodes are never touched.
        """
        rows = min((a.shape[0] for _, a in self.data.arrays()), default=0)
        raw = np.asarray(self.episode_ends[:], dtype=np.int64)
        try:
            ends = committed_ends(raw, rows, str(self.path))
        except StoreError as e:
            raise ExportError(f"{e}; nothing was changed (export never deletes committed episodes)") from None
        if ends.size < raw.size:
            log.warning("%s: dropping %d uncommitted episode_ends entries %s", self.path, raw.size - ends.size, raw[ends.size :][:8].tolist())
            self.episode_ends.resize((ends.size,))
        n = int(ends[-1]) if ends.size else 0
        rows_dropped = 0
        for _, arr in self.data.arrays():
            if arr.shape[0] != n:
                rows_dropped = max(rows_dropped, arr.shape[0] - n)
                arr.resize((n, *arr.shape[1:]))
        src = list(self.root.attrs.get(SOURCES_ATTR, []))
        fixed = (src + [None] * ends.size)[: ends.size]
        if fixed != src:
            self.root.attrs[SOURCES_ATTR] = fixed
        self.repaired = RepairReport(int(raw.size - ends.size), int(rows_dropped))

    def append(self, arrays: dict[str, np.ndarray], source: dict | None = None) -> int:
        """Append one episode's rows (every key the same length N >= 1) and commit it; returns its index.

        Everything is checked before the first row is written. ``source``: the episode file's
        provenance (:func:`episode_source`), recorded with the commit. If anything raises on the
        way, the rows written so far are dropped again and the store holds exactly its committed episodes.
        """
        lengths = {k: v.shape[0] for k, v in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise ExportError(f"episode arrays differ in length: {lengths}")
        n_new = next(iter(lengths.values()))
        if n_new < 1:
            raise ExportError("an episode needs at least one row, got 0")
        have = {k: a for k, a in self.data.arrays()}
        if self.n_episodes and set(have) != set(arrays):
            raise ExportError(f"episode keys {sorted(arrays)} differ from the dataset's {sorted(have)}")
        for k, v in arrays.items():
            arr = have.get(k)
            if arr is not None and (arr.shape[1:] != v.shape[1:] or arr.dtype != v.dtype):
                raise ExportError(f"key {k!r}: episode has {v.shape[1:]} {v.dtype}, dataset {arr.shape[1:]} {arr.dtype}")
        import zarr

        with zarr.config.set(WRITE_EVERY_CHUNK):
            self._write(arrays, have, n_new, source)
        if "obs_keys" not in self.root.attrs:
            self.root.attrs["obs_keys"] = sorted(k for k in arrays if k not in ("action", "timestamp_ns"))
        return self.n_episodes - 1

    def _write(self, arrays: dict[str, np.ndarray], have: dict, n_new: int, source: dict | None) -> None:
        """Rows first, provenance next, the end last (see the module docstring); rolled back on any error."""
        self.episode_ends = self.root["meta/episode_ends"]  # reopened under the write-every-chunk config
        try:
            for k in set(have) - set(arrays):  # left by an uncommitted first episode
                del self.data[k]
            for k, v in arrays.items():
                if k not in have:
                    rows = max(1, min(1024, (4 << 20) // max(1, v[0].nbytes)))
                    self.data.create_array(k, shape=(0, *v.shape[1:]), chunks=(rows, *v.shape[1:]), dtype=v.dtype)
                self.data[k].append(v, axis=0)
            # provenance first: an entry past the committed episodes is dropped on reopen
            self.root.attrs[SOURCES_ATTR] = [*self.sources, source]
            self._commit(self.n_steps + n_new)
        except BaseException:
            self._repair()
            raise


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_episodes` did.

    Attributes:
        path: the dataset.
        episodes: episodes appended.
        steps: rows appended.
        seconds: wall time [s].
        skipped_partial: files skipped as partial (recovered, or no end record).
        skipped_exported: files skipped because the dataset already holds them (same sha256).
        repaired: what opening the dataset dropped of a crashed earlier write.
    """

    path: Path
    episodes: int
    steps: int
    seconds: float
    skipped_partial: tuple[Path, ...] = ()
    skipped_exported: tuple[Path, ...] = ()
    repaired: RepairReport = RepairReport()


def export_episodes(
    paths: Iterable[str | Path],
    out: str | Path,
    config: ExportConfig = ExportConfig(),
    progress: Callable[[int], None] | None = None,
    include_partial: bool = False,
) -> ExportReport:
    """Append the episode files ``paths`` (in order) to the dataset ``out``.

    Skips files the dataset already holds (by content hash, so a re-run is idempotent) and,
    unless ``include_partial``, episodes that are partial (:attr:`Episode.partial`). Holds the
    dataset's writer lock from the first read of its hashes to the end.
    """
    import time

    from dfmp.lock import WriterLock

    t = time.perf_counter()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out} is a file, not a dataset folder")
    writer: DatasetWriter | None = None
    n_ep = steps = 0
    partial: list[Path] = []
    done: list[Path] = []
    with WriterLock(out, "dataset") as lock:
        exported = exported_hashes(out)
        for k, p in enumerate(map(Path, paths)):
            src = episode_source(p)
            if src["sha256"] in exported:
                done.append(p)
            else:
                ep = read_episode(p, cameras=config.image_hw is not None)
                if ep.partial and not include_partial:
                    log.warning("%s: %s; skipped", p, ep.incomplete)
                    partial.append(p)
                else:
                    arrays = episode_arrays(ep, config)
                    if writer is None:
                        m = ep.metadata
                        attrs = {"robot": m.robot, "task": m.task, "control_hz": config.control_hz, "joint_names": list(m.joint_names),
                                 "n_arms": m.n_arms, "action_space": config.action_space}
                        writer = DatasetWriter(out, attrs, lock=lock)
                    try:
                        writer.append(arrays, source=provenance(src, ep))
                    except ExportError as e:
                        raise ExportError(f"{p}: {e}") from None
                    exported.add(src["sha256"])
                    n_ep += 1
                    steps += arrays["action"].shape[0]
            if progress is not None:
                progress(k)
    repaired = writer.repaired if writer is not None else RepairReport()
    return ExportReport(out, n_ep, steps, time.perf_counter() - t, tuple(partial), tuple(done), repaired)


def _open_committed(path: str | Path):
    """(root group opened read-only, committed episode_ends (E,)) of a validated format-2 store."""
    import zarr

    p = Path(path)
    if not (p / ".zgroup").exists():
        raise ExportError(f"{p} is not a zarr (format 2) dataset")
    root = zarr.open_group(str(p), mode="r", zarr_format=2)
    try:
        return root, check_store(p, root)
    except StoreError as e:
        raise ExportError(str(e)) from None


def exported_hashes(path: str | Path) -> set[str]:
    """sha256 digests of the episode files a dataset's committed episodes came from (empty if none yet)."""
    if not (Path(path) / ".zgroup").exists():
        return set()
    root, ends = _open_committed(path)
    return {s["sha256"] for s in list(root.attrs.get(SOURCES_ATTR, []))[: ends.size] if s and "sha256" in s}


@dataclass(frozen=True)
class DatasetInfo:
    """Summary of a dataset: attrs, per-episode lengths, keys with shapes, action min/max (D_a,), and
    ``flagged``: (episode index, commands the safety layer rejected during it) for every such episode."""

    path: Path
    attrs: dict
    lengths: np.ndarray
    keys: dict[str, tuple]
    action_min: np.ndarray
    action_max: np.ndarray
    flagged: tuple[tuple[int, int], ...] = ()


def dataset_info(path: str | Path) -> DatasetInfo:
    """Read a dataset's summary (only committed episodes count)."""
    p = Path(path)
    root, ends = _open_committed(p)
    n = int(ends[-1]) if ends.size else 0
    data = root["data"]
    keys = {k: (n, *a.shape[1:]) for k, a in data.arrays()}
    act = np.asarray(data["action"][:n]) if "action" in data and n else np.zeros((0, 0), np.float32)
    lengths = np.diff(np.concatenate([[0], ends]))
    amin = act.min(axis=0) if act.size else np.zeros(0)
    amax = act.max(axis=0) if act.size else np.zeros(0)
    sources = list(root.attrs.get(SOURCES_ATTR, []))[: ends.size]
    flagged = tuple((i, int(s["rejected_commands"])) for i, s in enumerate(sources) if s and s.get("rejected_commands"))
    return DatasetInfo(p, dict(root.attrs), lengths, keys, amin, amax, flagged)


def plot_dataset(path: str | Path, out_png: str | Path, max_episodes: int = 20) -> Path:
    """Draw each action dimension over time for up to ``max_episodes`` episodes into a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root, ends = _open_committed(path)
    act = np.asarray(root["data/action"][: int(ends[-1]) if ends.size else 0])
    d = act.shape[1] if act.ndim == 2 else 0
    if d == 0:
        raise ExportError(f"{path} has no committed episodes to plot")
    hz = float(root.attrs.get("control_hz", 30.0))
    cols = min(4, d)
    rows = -(-d // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.2 * rows), squeeze=False)
    start = 0
    for e, end in enumerate(ends[:max_episodes]):
        seg = act[start:end]
        t = np.arange(seg.shape[0]) / hz
        for j in range(d):
            axes[j // cols][j % cols].plot(t, seg[:, j], lw=0.8, alpha=0.7, label=f"ep {e}")
        start = end
    for j in range(d):
        ax = axes[j // cols][j % cols]
        ax.set_title(f"action[{j}]", fontsize=8)
        ax.set_xlabel("t [s]", fontsize=7)
    fig.tight_layout()
    out = Path(out_png)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
