"""``dfmp train --relative``: end-effector xyz targets as offsets from each arm's TCP at the latest observation,
trained from an end-effector store and turned back into absolute targets at inference (``action_frame``)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from dfmp.deploy.eval import EvalConfig, evaluate
from dfmp.robots.kinematics import Kinematics
from dfmp.train.data.action_frame import ActionFrameError, to_absolute, to_relative, xyz_columns
from dfmp.train.data.dataset import EE_KEY, SequenceDataset
from dfmp.train.data.replay import DatasetError, ReplayBuffer, write_replay
from dfmp.train.errors import TrainError
from dfmp.train.trainer import TrainConfig, train

DT_NS = 33_333_333


def _store(path, action_space: str = "ee"):
    """3 scripted ``avoid`` rollouts on the sim UR5 (60 ticks): ``data/ee_pose`` from pin FK of the joints (as the
    robot node records it) and the actions as end-effector targets (``Kinematics.ee_actions``) or joint targets."""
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
    action = np.concatenate(actions)
    if action_space == "ee":
        action = kin.ee_actions(action)
    data = {"state": state, "action": action.astype(np.float32), "robot_q": state[:, :n_q].copy(),
            "timestamp_ns": np.arange(len(state), dtype=np.int64) * DT_NS,
            "ee_pose": np.stack([kin.fk(q).reshape(-1) for q in state[:, :n_q].astype(np.float64)]).astype(np.float32)}
    attrs = {"robot": "ur5", "task": "avoid", "action_space": action_space, "control_hz": 30, "obs_keys": ["state"]}
    return write_replay(path, ReplayBuffer(data, np.array(ends), attrs))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return _store(tmp_path_factory.mktemp("rel") / "avoid_ee.zarr")


@pytest.fixture(scope="module")
def joint_store(tmp_path_factory):
    return _store(tmp_path_factory.mktemp("rel_joint") / "avoid_joint.zarr", action_space="joint")


@pytest.fixture(scope="module")
def relative_policy(store, tmp_path_factory):
    import torch

    from dfmp.train.inference import InferencePolicy

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = train(TrainConfig(dataset=str(store), out=str(tmp_path_factory.mktemp("rel_run") / "run"), policy="dfmp",
                                preset="tiny", tokenizer="quantile", steps=4, device="cpu", progress=False,
                                val_fraction=0.0, relative=True))
        yield InferencePolicy.load(res.run_dir, device="cpu")
    finally:
        torch.set_num_threads(threads)


def test_the_frame_offsets_only_each_arms_xyz_columns():
    assert xyz_columns(16, 6).tolist() == [0, 1, 2, 8, 9, 10]
    rng = np.random.default_rng(0)
    chunk, tcp = rng.normal(size=(5, 16)).astype(np.float32), rng.normal(size=6).astype(np.float32)
    rel = to_relative(chunk, tcp)
    np.testing.assert_allclose(rel[:, [0, 1, 2]], chunk[:, [0, 1, 2]] - tcp[:3], atol=1e-6)
    np.testing.assert_allclose(rel[:, [8, 9, 10]], chunk[:, [8, 9, 10]] - tcp[3:], atol=1e-6)
    others = [3, 4, 5, 6, 7, 11, 12, 13, 14, 15]  # quaternions and grippers stay absolute
    np.testing.assert_array_equal(rel[:, others], chunk[:, others])
    np.testing.assert_allclose(to_absolute(rel, tcp), chunk, atol=1e-6)
    batch = np.stack([chunk, chunk + 1])
    np.testing.assert_allclose(to_absolute(to_relative(batch, np.stack([tcp, -tcp])), np.stack([tcp, -tcp])), batch,
                               atol=1e-5)
    for action_dim, ee_dim in ((14, 6), (16, 4), (8, 0)):
        with pytest.raises(ActionFrameError, match="end-effector"):
            xyz_columns(action_dim, ee_dim)


def test_relative_windows_are_the_absolute_ones_less_the_latest_tcp(store):
    rel = SequenceDataset(store, 2, 16, 8, val_fraction=0.0, tcp=True, relative=True)
    ab = SequenceDataset(store, 2, 16, 8, val_fraction=0.0, tcp=True)
    assert rel.relative and not ab.relative
    idx = np.arange(0, len(rel.train), 7)
    obs, a_rel = rel.train.batch(idx)
    _, a_abs = ab.train.batch(idx)
    tcp = rel.normalizers[EE_KEY].unnormalize(obs[EE_KEY][:, -1].numpy())  # (n, 3) the latest observation's TCP [m]
    back = to_absolute(rel.normalizers["action"].unnormalize(a_rel.numpy()), tcp)
    np.testing.assert_allclose(back, ab.normalizers["action"].unnormalize(a_abs.numpy()), atol=2e-5)
    assert np.abs(a_rel.numpy()).max() <= 1.0 + 1e-5  # the normalizer was fitted on the relative windows
    chunks = rel.train.action_chunks()
    np.testing.assert_allclose(chunks[idx], a_rel.numpy(), atol=1e-6)  # what the tokenizer is fitted on


def test_a_relative_frame_needs_end_effector_actions_and_tcp_positions(store, joint_store):
    with pytest.raises(DatasetError, match="end-effector xyz targets.*joint actions"):
        SequenceDataset(joint_store, 2, 16, 8, tcp=True, relative=True)
    with pytest.raises(DatasetError, match="--tcp"):
        SequenceDataset(store, 2, 16, 8, relative=True)


def test_dfmp_train_relative_on_joint_actions_is_one_error_line(joint_store, tmp_path):
    import subprocess

    p = subprocess.run([sys.executable, "-m", "dfmp", "train", "--dataset", str(joint_store), "--out", str(tmp_path / "r"),
                        "--preset", "tiny", "--steps", "2", "--relative", "--no-progress"],
                       capture_output=True, text=True, timeout=300)
    errors = [ln for ln in p.stderr.splitlines() if ln.startswith("error: ")]
    assert p.returncode == 2 and len(errors) == 1 and "joint actions" in errors[0], p.stderr
    assert not (tmp_path / "r").exists()


def _window(policy, store):
    import zarr

    root = zarr.open_group(str(store), mode="r")
    state = root["data/state"][10:12].astype(np.float32)
    ee = root["data/ee_pose"][10:12, :3].astype(np.float32)
    return {"state": state, EE_KEY: ee}


def test_a_relative_checkpoint_predicts_absolute_targets_from_the_latest_tcp(relative_policy, store):
    import torch

    p = relative_policy
    assert p.relative and p.ee_dim == 3 and p.config["action_frame"] == "tcp_relative"
    window = _window(p, store)
    chunk = p.predict(window, torch.Generator().manual_seed(0))
    raw = p.policy.predict_normalized(p.obs_tensors(window), generator=torch.Generator().manual_seed(0))[0]
    offsets = p.normalizers["action"].unnormalize(raw.float().numpy())
    np.testing.assert_allclose(chunk, to_absolute(offsets, window[EE_KEY][-1]), atol=1e-6)
    batch = p.predict_batch(p.obs_tensors(window), torch.Generator().manual_seed(0))
    np.testing.assert_allclose(batch[0], chunk, atol=1e-5)  # the batched path adds the same origin back


def test_a_relative_prefix_continues_the_plan_in_the_windows_frame(relative_policy, store):
    import torch

    p = relative_policy
    window = _window(p, store)
    plan = p.predict(window, torch.Generator().manual_seed(1))
    with pytest.raises(TrainError, match="obs_window"):
        p.prefix(plan, 4)
    cont = p.predict(window, torch.Generator().manual_seed(2), prefix=p.prefix(plan, 4, window))
    # the clamped rows come back as the plan's own targets (to the tokenizer's resolution), not shifted by the TCP
    assert np.abs(cont[:4] - plan[:4]).max() < 0.02
    assert np.linalg.norm(window[EE_KEY][-1]) > 0.2  # so a frame mix-up would have moved them by that much


def test_a_relative_checkpoint_evaluates_lock_step_deterministically(relative_policy):
    cfg = EvalConfig(episodes=1, seed=3, max_steps=24)
    a, b = evaluate(relative_policy, cfg), evaluate(relative_policy, cfg)
    assert a.per_episode == b.per_episode and a.per_episode[0].chunks == 3
