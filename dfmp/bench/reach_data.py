"""Synthetic joint-space reach episodes for a robot, in the replay layout: the smallest honest dataset
whose checkpoint the *live* path can run (state = joints + grippers, as the robot node publishes).

Each episode starts at home and moves every joint to a per-episode offset along a smooth-step
(3s² − 2s³) profile while the gripper closes over the second half; state_t = (q_t, g_t) and
action_t = (q_{t+1}, g_{t+1}), 30 Hz. :func:`train_cup_stack_checkpoint` is the bimanual counterpart: a
tiny run on one scripted ``cup_stack`` episode of ``panda_bimanual`` (16-D actions). Benchmark and test
material (``bench/deploy.py``, the deploy tests), not part of the product.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

CONTROL_HZ = 30


def reach_buffer(robot: str = "ur5", episodes: int = 12, length: int = 40, seed: int = 0, spread_rad: float = 0.3) -> Any:
    """A ``dfmp.train.data.replay.ReplayBuffer`` of ``episodes`` × ``length`` steps for ``robot`` (single arm)."""
    from dfmp.robots.spec import get_robot_spec
    from dfmp.train.data.replay import ReplayBuffer

    spec = get_robot_spec(robot)
    rng = np.random.default_rng(seed)
    states, actions = [], []
    for _ in range(episodes):
        goal = spec.q_home + rng.uniform(-spread_rad, spread_rad, spec.n_joints)
        s = np.linspace(0.0, 1.0, length + 1)[:, None]
        q = spec.q_home + (3 * s**2 - 2 * s**3) * (goal - spec.q_home)
        g = np.repeat(np.clip(2 * s - 1, 0, 1), spec.n_arms, axis=1)
        traj = np.hstack([q, g]).astype(np.float32)
        states.append(traj[:-1])
        actions.append(traj[1:])
    n = episodes * length
    data = {"state": np.concatenate(states), "action": np.concatenate(actions),
            "timestamp_ns": np.arange(n, dtype=np.int64) * (1_000_000_000 // CONTROL_HZ)}
    attrs = {"robot": robot, "task": "reach", "action_space": "joint", "control_hz": CONTROL_HZ, "obs_keys": ["state"]}
    return ReplayBuffer(data, np.arange(1, episodes + 1) * length, attrs)


def train_reach_checkpoint(root: str | Path, robot: str = "ur5", steps: int = 10, preset: str = "tiny",
                           policy: str = "dfmp") -> Path:
    """Write the reach dataset under ``root`` and train ``policy`` on it (CPU, one thread); returns the run folder."""
    from dfmp.train.data.replay import write_replay
    from dfmp.train.trainer import TrainConfig

    root = Path(root)
    ds = root / f"reach_{robot}.zarr"
    if not ds.exists():  # one dataset for every policy trained under ``root``
        ds = write_replay(ds, reach_buffer(robot))
    return _train_one_thread(TrainConfig(dataset=str(ds), out=str(root / f"run_{robot}_{policy}"), policy=policy, preset=preset,
                                         steps=steps, device="cpu", progress=False, val_fraction=0.0))


def train_cup_stack_checkpoint(root: str | Path, action_space: str = "joint", steps: int = 3) -> Path:
    """Record one short scripted ``cup_stack`` episode of ``panda_bimanual`` lock-step under ``root``
    (``dfmp collect --fast --action-space <action_space>``) and train a tiny DFMP on it (16-D actions: per arm
    7 joints or TCP xyz + wxyz, and the gripper); returns the run folder."""
    from dfmp.collect.session import CollectConfig, run_collect
    from dfmp.train.trainer import TrainConfig

    root = Path(root)
    run_collect(CollectConfig(robot="panda_bimanual", task="cup_stack", episodes=1, out=root / "data", fast=True, cameras=(),
                              max_seconds=1.5, keep_failures=True, action_space=action_space), progress=False)
    return _train_one_thread(TrainConfig(dataset=str(root / "data" / "dataset.zarr"), out=str(root / "run"), policy="dfmp",
                                         preset="tiny", steps=steps, batch_size=8, device="cpu", progress=False,
                                         val_fraction=0.0))


def _train_one_thread(config: Any) -> Path:
    """``train(config)`` on one torch thread (2 shared cores: more threads only contend); the run folder."""
    import torch

    from dfmp.train.trainer import train

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return Path(train(config).run_dir)
    finally:
        torch.set_num_threads(threads)
