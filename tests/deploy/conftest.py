"""Shared fixtures of the deploy tests: one tiny real DFMP checkpoint for the sim UR5 (trained once per session)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """Run folder of a tiny DFMP (preset ``tiny``, 10 steps) on synthetic UR5 reach episodes (state = q + gripper)."""
    from dfmp.bench.reach_data import train_reach_checkpoint

    return train_reach_checkpoint(tmp_path_factory.mktemp("deploy_ckpt"))


@pytest.fixture(scope="session")
def tiny_policy(tiny_run):
    from dfmp.train.inference import InferencePolicy

    return InferencePolicy.load(tiny_run, device="cpu")


@pytest.fixture(scope="session")
def avoid_run(tmp_path_factory):
    """Run folder of a tiny DFMP trained 10 steps on 3 scripted `avoid` rollouts (60 ticks each) (sim UR5, joint space)."""
    import torch

    from dfmp.sim.rollout import rollout
    from dfmp.sim.tasks import make_task
    from dfmp.train.data.replay import ReplayBuffer, write_replay
    from dfmp.train.trainer import TrainConfig, train

    task = make_task("avoid", robot="ur5")
    states, actions, ends = [], [], []
    for seed in range(3):
        r = rollout(task, task.expert, seed, max_steps=60, record=True)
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


@pytest.fixture(scope="session")
def camera_run(tmp_path_factory):
    """Run folder of a tiny camera DFMP (front camera 32x32 + robot and object state), trained 3 steps on 2
    scripted pick_place episodes recorded lock-step by ``dfmp collect --fast`` (so the dataset names its joints)."""
    import torch

    from dfmp.collect.session import CollectConfig, run_collect
    from dfmp.train.trainer import TrainConfig, train

    root = tmp_path_factory.mktemp("deploy_camera")
    run_collect(CollectConfig(robot="ur5", task="pick_place", episodes=2, out=root / "data", fast=True, cameras=("front",),
                              image_hw=(32, 32), max_seconds=1.5, keep_failures=True), progress=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = train(TrainConfig(dataset=str(root / "data" / "dataset.zarr"), out=str(root / "run"), policy="dfmp",
                                preset="tiny", steps=3, batch_size=8, cameras=("front",), privileged=True, device="cpu",
                                progress=False, val_fraction=0.0))
    finally:
        torch.set_num_threads(threads)
    return res.run_dir


@pytest.fixture(scope="session")
def diffusion_run(tmp_path_factory):
    """Run folder of a tiny diffusion baseline (10 steps) on the same reach episodes: a policy that cannot
    continue a plan."""
    from dfmp.bench.reach_data import train_reach_checkpoint

    return train_reach_checkpoint(tmp_path_factory.mktemp("deploy_diffusion"), policy="diffusion")


@pytest.fixture(scope="session")
def diffusion_policy(diffusion_run):
    from dfmp.train.inference import InferencePolicy

    return InferencePolicy.load(diffusion_run, device="cpu")


@pytest.fixture(scope="session")
def bimanual_ee_run(tmp_path_factory):
    """Run folder of a tiny DFMP on end-effector actions of two Pandas (cup_stack, 8 per arm), trained 3 steps on one
    short scripted episode recorded lock-step by ``dfmp collect --fast --action-space ee``."""
    from dfmp.bench.reach_data import train_cup_stack_checkpoint

    return train_cup_stack_checkpoint(tmp_path_factory.mktemp("deploy_bimanual"), action_space="ee")
