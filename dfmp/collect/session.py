"""A collection session: episodes recorded one after the other, kept or discarded, exported.

:func:`run_collect` is what ``dfmp collect`` runs. ``fast`` mode drives the sim lock-step in this
process (:func:`dfmp.collect.lockstep.record_episode`); every kept episode is appended to
``OUT/dataset.zarr`` right after it is written, so the dataset always holds whole episodes.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from dfmp.collect.errors import CollectError, ExportError
from dfmp.collect.export import DatasetWriter, ExportConfig, append_episode
from dfmp.collect.recorder import EpisodeFiles, EpisodeMetadata, EpisodeRecorder


@dataclass(frozen=True)
class CollectConfig:
    """Everything ``dfmp collect`` was asked (see its --help); ``image_hw`` is (H, W) [px].

    ``sim=False`` drives a real robot: ``driver`` (``ur5``, ``franka``, ``kinematic``) with
    ``driver_kwargs`` (e.g. ``{"host": "192.168.1.10"}``), cameras from ``camera_sources``
    ((name, V4L2 index or file), ...), a gello leader, and episodes ended by the operator.
    """

    robot: str = "ur5"
    task: str = "pick_place"
    leader: str = "scripted"
    episodes: int = 5
    out: Path = Path("data/run")
    fast: bool = True
    cameras: tuple[str, ...] = ("front",)
    image_hw: tuple[int, int] = (96, 96)
    control_hz: float = 30.0
    seed: int = 0
    resume: bool = False
    keep_failures: bool = False
    max_seconds: float = 0.0
    port: str = ""
    leader_hz: float = 100.0
    reset_s: float = 0.5
    sim: bool = True
    driver: str = ""
    driver_kwargs: dict = field(default_factory=dict)
    camera_sources: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise CollectError(f"episodes must be >= 1, got {self.episodes}")
        for name, low, strict in (("control_hz", 0.0, True), ("leader_hz", 0.0, True), ("reset_s", 0.0, False), ("max_seconds", 0.0, False)):
            v = getattr(self, name)
            ok = isinstance(v, int | float) and math.isfinite(v) and (v > low if strict else v >= low)
            if not ok:
                rule = f"> {low:g}" if strict else f">= {low:g}"
                extra = " (0 = the task's own limit)" if name == "max_seconds" else ""
                raise CollectError(f"{name} must be a finite number {rule}{extra}, got {v!r}")
        if len(self.image_hw) != 2 or min(self.image_hw) < 1:
            raise CollectError(f"image_hw must be (H, W) with both >= 1 px, got {self.image_hw}")
        if self.leader == "gello" and not self.port:
            raise CollectError("the gello leader needs --port (see `dfmp ports`)")
        if not self.sim and self.leader != "gello":
            raise CollectError(f"a real robot is teleoperated with the gello leader, not {self.leader!r}")
        if not self.sim and self.fast:
            raise CollectError("--fast (lock-step) needs --sim")


@dataclass(frozen=True)
class CollectReport:
    """Kept / failed (task said no) / discarded counts, output paths, wall time [s]."""

    kept: int
    failed: int
    discarded: int
    episodes_dir: Path
    dataset: Path
    seconds: float


def run_collect(cfg: CollectConfig, progress: bool = True) -> CollectReport:
    """Record ``cfg.episodes`` kept episodes into ``cfg.out`` (see the module docstring)."""
    if not cfg.fast:
        from dfmp.collect.live import run_live_collect

        return run_live_collect(cfg)
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from dfmp.collect.lockstep import record_episode
    from dfmp.sim.tasks import make_task

    out = Path(cfg.out)
    files = EpisodeFiles(out / "episodes")
    if files.existing() and not cfg.resume:
        raise CollectError(f"{files.dir} already holds {len(files.existing())} episodes; pass --resume to add to them")
    task = make_task(cfg.task, robot=cfg.robot, cameras=cfg.cameras, image_size=cfg.image_hw)
    max_steps = int(cfg.max_seconds * cfg.control_hz) if cfg.max_seconds else None
    export_cfg = ExportConfig(control_hz=cfg.control_hz, image_hw=cfg.image_hw if cfg.cameras else None)
    writer = DatasetWriter(out / "dataset.zarr", {"robot": cfg.robot, "task": cfg.task, "control_hz": cfg.control_hz, "joint_names": list(task.robot.joint_names), "n_arms": task.robot.n_arms})
    kept = failed = discarded = 0
    t0 = time.perf_counter()
    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn())
    try:
        writer.check_images(cfg.cameras, export_cfg.image_hw)  # a --resume that does not fit fails before recording
        with Progress(*columns, disable=not progress) as bar:
            job = bar.add_task("episodes", total=cfg.episodes)
            attempts = 0
            while kept < cfg.episodes:
                if attempts >= 3 * cfg.episodes + 10:
                    raise CollectError(f"gave up after {attempts} attempts: only {kept} episodes succeeded")
                idx = files.next_index()
                seed = cfg.seed + idx
                meta = EpisodeMetadata(
                    robot=cfg.robot, task=cfg.task, episode=idx, control_hz=cfg.control_hz, leader=cfg.leader,
                    joint_names=task.robot.joint_names, n_arms=task.robot.n_arms,
                    rates_hz={"state": cfg.control_hz, "command": cfg.control_hz, **{f"camera/{c}": cfg.control_hz for c in cfg.cameras}},
                    extra={"seed": str(seed), "mode": "lockstep"},
                )
                path = files.path(idx)
                rec = EpisodeRecorder(path, meta)
                try:
                    outcome = record_episode(task, seed, rec, max_steps=max_steps, control_hz=cfg.control_hz)
                except BaseException:
                    rec.abort()
                    files.discard(path)
                    raise
                attempts += 1
                rec.close({"success": str(outcome.success).lower(), "steps": str(outcome.steps), "mode": str(outcome.mode)})
                if not outcome.success:
                    failed += 1
                if outcome.success or cfg.keep_failures:
                    try:
                        append_episode(writer, path, export_cfg)
                    except ExportError as e:
                        raise CollectError(f"{files.reject(path)}: the dataset refused it ({e})") from None
                    kept += 1
                    bar.advance(job)
                else:
                    files.discard(path)
                    discarded += 1
                bar.update(job, description=f"episode {idx} seed {seed} {'ok' if outcome.success else 'failed'} ({outcome.steps} ticks)")
    finally:
        task.close()
        writer.close()  # the writer locks of episodes/ and dataset.zarr
        files.close()
    return CollectReport(kept, failed, discarded, files.dir, writer.path, time.perf_counter() - t0)
