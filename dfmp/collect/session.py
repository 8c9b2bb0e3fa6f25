"""A collection session: :func:`run_collect` is what ``dfmp collect`` runs.

``fast`` mode drives the sim lock-step in this process (:func:`dfmp.collect.lockstep.record_episode`);
otherwise :func:`dfmp.collect.live.run_live_collect` runs the live process graph. Both go through the
one episode loop of :mod:`dfmp.collect.loop`.
"""

from __future__ import annotations

from pathlib import Path

from dfmp.collect.config import CollectConfig, CollectReport
from dfmp.collect.loop import Session, Take, run_episodes
from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder

__all__ = ["CollectConfig", "CollectReport", "run_collect"]


def run_collect(cfg: CollectConfig, progress: bool = True) -> CollectReport:
    """Record ``cfg.episodes`` kept episodes into ``cfg.out`` (see the module docstring)."""
    if not cfg.fast:
        from dfmp.collect.live import run_live_collect

        return run_live_collect(cfg)
    return run_lockstep_collect(cfg, progress)


def run_lockstep_collect(cfg: CollectConfig, progress: bool = True) -> CollectReport:
    """``--fast``: the sim task and the scripted leader lock-step in this process."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from dfmp.collect.lockstep import record_episode
    from dfmp.sim.tasks import make_task

    task = make_task(cfg.task, robot=cfg.robot, cameras=cfg.cameras, image_size=cfg.image_hw)
    max_steps = int(cfg.max_seconds * cfg.control_hz) if cfg.max_seconds else None
    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn())
    session = None
    try:
        session = Session.open(cfg, task.robot.joint_names, task.robot.n_arms, cameras=bool(cfg.cameras))
        with Progress(*columns, disable=not progress) as bar:
            job = bar.add_task("episodes", total=cfg.episodes)

            def record(idx: int, seed: int, path: Path) -> Take:
                meta = EpisodeMetadata(
                    robot=cfg.robot, task=cfg.task, episode=idx, control_hz=cfg.control_hz, leader=cfg.leader,
                    joint_names=task.robot.joint_names, n_arms=task.robot.n_arms,
                    rates_hz={"state": cfg.control_hz, "command": cfg.control_hz, **{f"camera/{c}": cfg.control_hz for c in cfg.cameras}},
                    extra={"seed": str(seed), "mode": "lockstep"},
                )
                rec = EpisodeRecorder(path, meta)
                try:
                    outcome = record_episode(task, seed, rec, max_steps=max_steps, control_hz=cfg.control_hz)
                except BaseException:
                    rec.abort()
                    session.files.discard(path)
                    raise
                rec.close({"success": str(outcome.success).lower(), "steps": str(outcome.steps), "mode": str(outcome.mode)})
                return Take(outcome.success, outcome.success or cfg.keep_failures, note=f"{outcome.steps} ticks")

            def done(idx: int, seed: int, take: Take, kept: bool) -> None:
                if kept:
                    bar.advance(job)
                bar.update(job, description=f"episode {idx} seed {seed} {'ok' if take.success else 'failed'} ({take.note})")

            return run_episodes(session, record, done)
    finally:
        task.close()
        if session is not None:
            session.close()
