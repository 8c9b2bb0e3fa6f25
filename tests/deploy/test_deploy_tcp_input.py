"""``dfmp train --tcp``: a policy conditioned on each arm's TCP position, trained from ``data/ee_pose`` and fed at
inference by the deploy runner from the forward kinematics of the observed joints."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from dfmp.deploy.eval import EvalConfig, evaluate
from dfmp.deploy.runner import ObsWindow, PolicyRunner
from dfmp.robots.kinematics import Kinematics
from dfmp.robots.spec import get_robot_spec
from dfmp.train.data.dataset import EE_KEY, SequenceDataset
from dfmp.train.data.replay import DatasetError, ReplayBuffer, write_replay
from dfmp.train.errors import TrainError
from dfmp.train.trainer import TrainConfig, train

DT_NS = 33_333_333


def _avoid_store(path, with_ee: bool = True):
    """3 scripted ``avoid`` rollouts on the sim UR5 (60 ticks), ``data/ee_pose`` from pin FK of the joints (as
    the robot node records it)."""
    from dfmp.sim.rollout import rollout
    from dfmp.sim.tasks import make_task

    task = make_task("avoid", robot="ur5")
    kin = Kinematics(task.robot)
    states, actions, ends = [], [], []
    try:
        for seed in range(3):
            r = rollout(task, task.expert, seed, max_steps=60, record=True)
            states.append(r.states)
            actions.append(r.actions)
            ends.append(sum(len(s) for s in states))
        n_q = task.robot.n_joints
    finally:
        task.close()
    state = np.concatenate(states).astype(np.float32)
    data = {"state": state, "action": np.concatenate(actions).astype(np.float32), "robot_q": state[:, :n_q].copy(),
            "timestamp_ns": np.arange(len(state), dtype=np.int64) * DT_NS}
    if with_ee:
        data["ee_pose"] = np.stack([kin.fk(q).reshape(-1) for q in state[:, :n_q].astype(np.float64)]).astype(np.float32)
    attrs = {"robot": "ur5", "task": "avoid", "action_space": "joint", "control_hz": 30, "obs_keys": ["state"]}
    return write_replay(path, ReplayBuffer(data, np.array(ends), attrs))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return _avoid_store(tmp_path_factory.mktemp("tcp") / "avoid.zarr")


@pytest.fixture(scope="module")
def tcp_policy(store, tmp_path_factory):
    import torch

    from dfmp.train.inference import InferencePolicy

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = train(TrainConfig(dataset=str(store), out=str(tmp_path_factory.mktemp("tcp_run") / "run"), policy="dfmp",
                                preset="tiny", steps=4, device="cpu", progress=False, val_fraction=0.0, tcp=True))
        yield InferencePolicy.load(res.run_dir, device="cpu")
    finally:
        torch.set_num_threads(threads)


def test_batches_carry_the_normalized_tcp_positions_of_the_store(store):
    import zarr

    root = zarr.open_group(str(store), mode="r")
    ds = SequenceDataset(store, 2, 16, 8, val_fraction=0.0, tcp=True)
    assert ds.ee_dim == 3 and ds.obs_dim == root["data/state"].shape[1]  # the state itself is unchanged
    obs, _ = ds.train.batch(np.arange(4))
    ee = root["data/ee_pose"][:, :3]
    win = ds.train.sampler.windows(np.arange(4))[:, :2]
    want = ds.normalizers[EE_KEY].normalize(ee[win].astype(np.float32))
    assert obs[EE_KEY].shape == (4, 2, 3)
    np.testing.assert_allclose(obs[EE_KEY].numpy(), want, atol=1e-6)
    assert EE_KEY not in SequenceDataset(store, 2, 16, 8, val_fraction=0.0).train.batch(np.arange(2))[0]


def test_a_store_without_ee_poses_is_refused_by_name(tmp_path):
    path = _avoid_store(tmp_path / "no_ee.zarr", with_ee=False)
    with pytest.raises(DatasetError, match="data/ee_pose"):
        SequenceDataset(path, 2, 16, 8, tcp=True)
    with pytest.raises(DatasetError, match="does not exist"):  # a missing store is still reported as missing
        SequenceDataset(tmp_path / "nowhere.zarr", 2, 16, 8, tcp=True)


def test_the_tcp_width_comes_from_the_flag_not_from_set(store, tmp_path):
    with pytest.raises(TrainError, match="--tcp"):
        train(TrainConfig(dataset=str(store), out=str(tmp_path / "r"), policy="dfmp", preset="tiny", steps=2,
                          device="cpu", progress=False, policy_overrides={"obs_encoder": {"ee_dim": 3}}))


def test_a_tcp_run_resumes_with_its_own_command_line(store, tmp_path):
    from dfmp.train import checkpoint as ckpt

    kw = dict(dataset=str(store), out=str(tmp_path / "r"), policy="dfmp", preset="tiny", steps=4, device="cpu",
              progress=False, val_fraction=0.0, tcp=True, policy_overrides={"obs_encoder": {"state_hidden": [16]}})
    train(TrainConfig(**kw, until=2))
    res = train(TrainConfig(**kw, resume=True))  # the same --set obs_encoder: its saved ee_dim is --tcp's, not a change
    assert res.step == 4
    assert ckpt.load_config(tmp_path / "r")["policy_config"]["obs_encoder"] == {"state_hidden": [16], "ee_dim": 3}


def test_the_checkpoint_takes_tcp_positions_and_the_runner_computes_them_from_the_joints(tcp_policy):
    assert tcp_policy.ee_dim == 3 and tcp_policy.config["policy_config"]["obs_encoder"]["ee_dim"] == 3
    spec = get_robot_spec("ur5")
    q = np.tile(spec.q_home, (2, 1)) + np.array([[0.0] * 6, [0.05, -0.1, 0.1, 0.0, 0.2, 0.0]])
    state = np.concatenate([q, np.zeros((2, tcp_policy.shapes.obs_dim - 6))], axis=1).astype(np.float32)  # + gripper, pillar
    window = ObsWindow(DT_NS, np.array([0, DT_NS]), state)
    runner = PolicyRunner(tcp_policy, DT_NS)
    seen = runner._policy_input(window)[EE_KEY]
    np.testing.assert_allclose(seen, np.stack([Kinematics(spec).fk(x)[0, :3] for x in q]), atol=1e-6)

    import torch

    def chunk(ee):
        return tcp_policy.predict({"state": state, EE_KEY: ee}, torch.Generator().manual_seed(0))

    assert not np.allclose(chunk(seen), chunk(seen + np.float32(0.05)))  # the network reads the input
    np.testing.assert_array_equal(runner.infer(window).chunk.actions, chunk(seen))
    with pytest.raises(TrainError, match="--tcp"):
        tcp_policy.predict({"state": state})
    with pytest.raises(TrainError, match="NaN"):
        tcp_policy.predict({"state": state, EE_KEY: np.full((2, 3), np.nan, np.float32)})


def test_a_tcp_checkpoint_evaluates_lock_step_deterministically(tcp_policy):
    cfg = EvalConfig(episodes=1, seed=3, max_steps=16)
    a, b = evaluate(tcp_policy, cfg), evaluate(tcp_policy, cfg)
    assert a.per_episode == b.per_episode and a.per_episode[0].chunks == 2


def test_dfmp_train_tcp_on_a_store_without_ee_poses_is_one_error_line(tmp_path):
    import subprocess

    path = _avoid_store(tmp_path / "no_ee.zarr", with_ee=False)
    p = subprocess.run([sys.executable, "-m", "dfmp", "train", "--dataset", str(path), "--out", str(tmp_path / "r"),
                        "--preset", "tiny", "--steps", "2", "--tcp", "--no-progress"],
                       capture_output=True, text=True, timeout=300)
    errors = [ln for ln in p.stderr.splitlines() if ln.startswith("error: ")]
    assert p.returncode == 2 and len(errors) == 1 and "data/ee_pose" in errors[0], p.stderr
    assert not (tmp_path / "r").exists()
