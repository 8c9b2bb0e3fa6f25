"""Shared fixtures of the deploy tests: one tiny real DFMP checkpoint for the sim UR5 (trained once per session)."""

from __future__ import annotations

import numpy as np
import pytest

from robots.spec import get_robot_spec


def ur5_reach_buffer(episodes: int = 12, length: int = 40, seed: int = 0):
    """Joint-space UR5 episodes: from home, every joint ramps to a per-episode offset; the gripper closes.
    state = q (6) + gripper (1), action = next target (7): what the live robot observes and takes."""
    from train.data.replay import ReplayBuffer

    spec = get_robot_spec("ur5")
    rng = np.random.default_rng(seed)
    states, actions = [], []
    for _ in range(episodes):
        goal = spec.q_home + rng.uniform(-0.3, 0.3, 6)
        s = np.linspace(0.0, 1.0, length + 1)[:, None]
        q = spec.q_home + (3 * s**2 - 2 * s**3) * (goal - spec.q_home)
        g = np.clip(2 * s - 1, 0, 1)
        traj = np.hstack([q, g]).astype(np.float32)
        states.append(traj[:-1])
        actions.append(traj[1:])
    n = episodes * length
    data = {"state": np.concatenate(states), "action": np.concatenate(actions),
            "timestamp_ns": np.arange(n, dtype=np.int64) * 33_333_333}
    attrs = {"robot": "ur5", "task": "reach", "action_space": "joint", "control_hz": 30, "obs_keys": ["state"]}
    return ReplayBuffer(data, np.arange(1, episodes + 1) * length, attrs)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """Run folder of a tiny DFMP (preset ``tiny``, 10 steps) on :func:`ur5_reach_buffer`."""
    import torch

    from train.data.replay import write_replay
    from train.trainer import TrainConfig, train

    root = tmp_path_factory.mktemp("deploy_ckpt")
    ds = write_replay(root / "reach.zarr", ur5_reach_buffer())
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # 2 shared cores: more threads only contend
    try:
        res = train(TrainConfig(dataset=str(ds), out=str(root / "run"), policy="dfmp", preset="tiny", steps=10,
                                device="cpu", progress=False, val_fraction=0.0))
    finally:
        torch.set_num_threads(threads)
    return res.run_dir


@pytest.fixture(scope="session")
def tiny_policy(tiny_run):
    from train.inference import InferencePolicy

    return InferencePolicy.load(tiny_run, device="cpu")


@pytest.fixture(scope="session")
def avoid_run(tmp_path_factory):
    """Run folder of a tiny DFMP trained 10 steps on 4 scripted `avoid` rollouts (sim UR5, joint space)."""
    import torch

    from sim.rollout import rollout
    from sim.tasks import make_task
    from train.data.replay import ReplayBuffer, write_replay
    from train.trainer import TrainConfig, train

    task = make_task("avoid", robot="ur5")
    states, actions, ends = [], [], []
    for seed in range(4):
        r = rollout(task, task.expert, seed, record=True)
        states.append(r.states)
        actions.append(r.actions)
        ends.append(sum(len(s) for s in states))
    task.close()
    n = ends[-1]
    data = {"state": np.concatenate(states).astype(np.float32), "action": np.concatenate(actions).astype(np.float32),
            "timestamp_ns": np.arange(n, dtype=np.int64) * 33_333_333}
    attrs = {"robot": "ur5", "task": "avoid", "action_space": "joint", "control_hz": 30, "obs_keys": ["state"]}
    root = tmp_path_factory.mktemp("deploy_avoid")
    ds = write_replay(root / "avoid.zarr", ReplayBuffer(data, np.array(ends), attrs))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = train(TrainConfig(dataset=str(ds), out=str(root / "run"), policy="dfmp", preset="tiny", steps=10,
                                device="cpu", progress=False, val_fraction=0.0))
    finally:
        torch.set_num_threads(threads)
    return res.run_dir
