"""The one episode loop of ``dfmp collect``, lock-step and live alike.

:func:`run_episodes` numbers the episodes, seeds them (``cfg.seed + index``, plus one for every failed take
discarded before it in this session: a scripted expert is deterministic, so retrying the seed it failed would
fail again until the attempt limit), asks a ``record``
callable for each one, appends every kept episode to ``OUT/dataset.zarr`` right after it is written
(so the dataset always holds whole episodes), discards the rest, and gives up after
``3 · episodes + 10`` attempts. Lock-step (:mod:`dfmp.collect.session`) and live
(:mod:`dfmp.collect.live`) differ only in how one episode is recorded.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from dfmp.collect.config import CollectConfig, CollectReport
from dfmp.collect.errors import CollectError, ExportError
from dfmp.collect.export import DatasetWriter, ExportConfig, append_episode
from dfmp.collect.recorder import EpisodeFiles


@dataclass(frozen=True)
class Take:
    """One recorded episode: did the task (or operator) call it a success, is it kept, does the session stop."""

    success: bool
    keep: bool
    stop: bool = False
    note: str = ""


@dataclass
class Session:
    """The output of a collection: episode files, the dataset writer and how episodes are exported."""

    cfg: CollectConfig
    files: EpisodeFiles
    writer: DatasetWriter
    export: ExportConfig

    @classmethod
    def open(cls, cfg: CollectConfig, joint_names: tuple[str, ...], n_arms: int, cameras: tuple[str, ...]) -> Session:
        """Refuse an OUT holding episodes unless ``cfg.resume``; open (or create) its dataset."""
        out = Path(cfg.out)
        files = EpisodeFiles(out / "episodes")
        if files.existing() and not cfg.resume:
            raise CollectError(f"{files.dir} already holds {len(files.existing())} episodes; pass --resume to add to them")
        export = ExportConfig(control_hz=cfg.control_hz, image_hw=tuple(cfg.image_hw) if cameras else None,
                              action_space=cfg.action_space)
        writer = DatasetWriter(out / "dataset.zarr", {"robot": cfg.robot, "task": cfg.task, "control_hz": cfg.control_hz,
                                                      "joint_names": list(joint_names), "n_arms": n_arms,
                                                      "action_space": cfg.action_space})
        session = cls(cfg, files, writer, export)
        try:  # a --resume whose cameras or image size do not fit the dataset fails before anything is recorded
            writer.check_images(cameras, export.image_hw)
        except BaseException:
            session.close()
            raise
        return session

    def close(self) -> None:
        """Release the writer locks of ``episodes/`` and ``dataset.zarr``."""
        self.writer.close()
        self.files.close()


def run_episodes(session: Session, record: Callable[[int, int, Path], Take],
                 done: Callable[[int, int, Take, bool], None] | None = None,
                 stopping: Callable[[], bool] = lambda: False) -> CollectReport:
    """Record until ``cfg.episodes`` are kept (see the module docstring).

    Args:
        record: ``(index, seed, path) -> Take``; writes the episode's MCAP at ``path``.
        done: called after each episode with ``(index, seed, take, kept)`` (progress display).
        stopping: polled before each episode (a live session stopping on SIGINT).
    """
    cfg, files = session.cfg, session.files
    kept = failed = discarded = attempts = skipped = 0
    t0 = time.perf_counter()
    while kept < cfg.episodes and not stopping():
        if attempts >= 3 * cfg.episodes + 10:
            raise CollectError(f"gave up after {attempts} attempts: only {kept} episodes kept")
        attempts += 1
        idx = files.next_index()
        seed = cfg.seed + idx + skipped
        path = files.path(idx)
        take = record(idx, seed, path)
        if not take.success:
            failed += 1
        if take.keep:
            try:
                append_episode(session.writer, path, session.export)
            except ExportError as e:  # moved aside, so no later export trips over it
                raise CollectError(f"{files.reject(path)}: the dataset refused it ({e})") from None
            kept += 1
        else:
            files.discard(path)
            discarded += 1
            skipped += not take.success  # a failed take moves on to the next scene; an operator's discard retries it
        if done is not None:
            done(idx, seed, take, take.keep)
        if take.stop:
            break
    return CollectReport(kept, failed, discarded, files.dir, session.writer.path, time.perf_counter() - t0)
