"""Camera runs: proprioception-only state by default (object state only with ``privileged``), images read
once per dataset, and the CPU camera preset trains into a checkpoint that predicts and evaluates in sim."""

import numpy as np
import pytest
import torch
import zarr

from dfmp.train.data.dataset import PROPRIO, SequenceDataset
from dfmp.train.data.replay import DatasetError, ReplayBuffer, write_replay
from dfmp.train.presets import get_preset
from dfmp.train.trainer import TrainConfig, train

N_JOINTS, N_OBJ, SIZE = 6, 7, 32


def sim_like_buffer(episodes: int = 4, length: int = 24, seed: int = 0, size: int = SIZE) -> ReplayBuffer:
    """A store in the layout ``dfmp collect`` exports for the sim UR5 (state = q, gripper, object state),
    with front and wrist images in which a bright square sits where the object is."""
    rng = np.random.default_rng(seed)
    n = episodes * length
    q = rng.uniform(-1, 1, (n, N_JOINTS)).astype(np.float32)
    g = rng.uniform(0, 1, (n, 1)).astype(np.float32)
    obj = rng.uniform(-0.5, 0.5, (n, N_OBJ)).astype(np.float32)
    images = {}
    for cam in ("front", "wrist"):
        img = np.zeros((n, size, size, 3), np.uint8)
        rows = ((obj[:, 0] + 0.5) * (size - 4)).astype(int)
        cols = ((obj[:, 1] + 0.5) * (size - 4)).astype(int)
        for i in range(n):
            img[i, rows[i] : rows[i] + 4, cols[i] : cols[i] + 4] = 255
        images[f"images_{cam}"] = img
    data = {"state": np.concatenate([q, g, obj], axis=1), "robot_q": q, "object_state": obj,
            "action": np.concatenate([q, g], axis=1) + 0.01, **images}
    attrs = {"robot": "ur5", "task": "pick_place", "action_space": "joint", "control_hz": 30,
             "joint_names": [f"j{i}" for i in range(N_JOINTS)], "n_arms": 1}
    return ReplayBuffer(data, np.arange(1, episodes + 1, dtype=np.int64) * length, attrs)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return str(write_replay(tmp_path_factory.mktemp("vision") / "sim.zarr", sim_like_buffer()))


def test_camera_runs_see_proprioception_only_unless_privileged(store):
    cams = ("front", "wrist")
    plain = SequenceDataset(store, 2, 8, 4, cameras=cams)
    assert plain.obs_dim == N_JOINTS + 1 and plain.state_features == PROPRIO and not plain.privileged
    obs, _ = plain.train.random_batch(4, torch.Generator().manual_seed(0))
    assert obs["state"].shape == (4, 2, N_JOINTS + 1)
    # the kept columns are exactly q and gripper: unnormalized, they match data/robot_q
    buf = plain.buffer
    np.testing.assert_allclose(plain.normalizers["state"].max.numpy()[:N_JOINTS], buf.data["robot_q"].max(0), atol=1e-5)
    privileged = SequenceDataset(store, 2, 8, 4, cameras=cams, privileged=True)
    assert privileged.obs_dim == N_JOINTS + 1 + N_OBJ and privileged.state_features[-1] == "object_state"
    state_only = SequenceDataset(store, 2, 8, 4)  # no cameras: the object state is the only view of the task
    assert state_only.obs_dim == N_JOINTS + 1 + N_OBJ


def test_a_state_that_does_not_end_with_the_object_state_is_refused(tmp_path):
    buf = sim_like_buffer(episodes=2, length=12)
    buf.data["object_state"] = buf.data["object_state"][:, ::-1].copy()
    path = write_replay(tmp_path / "bad.zarr", buf)
    with pytest.raises(DatasetError, match="does not end with data/object_state"):
        SequenceDataset(path, 2, 8, 4, cameras=("front",))


def test_images_are_read_from_the_store_once_per_dataset_not_per_batch(store, monkeypatch):
    reads: dict[str, int] = {}
    original = zarr.Array.__getitem__

    def counting(self, key):
        reads[self.basename] = reads.get(self.basename, 0) + 1
        return original(self, key)

    monkeypatch.setattr(zarr.Array, "__getitem__", counting)
    ds = SequenceDataset(store, 2, 8, 4, cameras=("front", "wrist"))
    before = dict(reads)
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        obs, _ = ds.train.random_batch(8, gen)
        assert obs["images/front"].shape == (8, 2, SIZE, SIZE, 3)
    assert reads == before  # batches never touch the store
    assert before["images_front"] == 1 and before["images_wrist"] == 1


def test_cpu_camera_preset_trains_and_its_checkpoint_predicts_and_evaluates(store, tmp_path):
    from dfmp.deploy.eval import EvalConfig, evaluate
    from dfmp.train.checkpoint import load_config
    from dfmp.train.inference import InferencePolicy

    preset = get_preset("vision_cpu")
    assert preset.cameras == ("front", "wrist") and preset.backbone == "small_cnn"
    res = train(TrainConfig(dataset=store, out=str(tmp_path / "run"), preset="vision_cpu", steps=3, batch_size=8,
                            device="cpu", log_every=1, val_every=3, checkpoint_every=3, progress=False))
    assert res.step == 3 and np.isfinite(res.loss)
    cfg = load_config(tmp_path / "run")
    assert [(f["name"], f["source"]) for f in cfg["features"]] == [
        ("state/arm", "proprioception"), ("images/front", "camera"), ("images/wrist", "camera")]
    assert cfg["train"]["privileged"] is False
    assert cfg["policy_config"]["obs_encoder"]["backbone"] == "small_cnn"
    policy = InferencePolicy.load(tmp_path / "run", device="cpu")
    window = {"state": np.zeros((2, N_JOINTS + 1)),
              **{f"images/{c}": np.zeros((2, SIZE, SIZE, 3), np.uint8) for c in ("front", "wrist")}}
    chunk = policy.predict(window)
    assert chunk.shape == (16, 7) and np.isfinite(chunk).all()
    # lock-step in the sim: the task's state carries the object, the policy gets the proprioception prefix
    out = evaluate(policy, EvalConfig(task="pick_place", robot="ur5", episodes=1, seed=0, max_steps=12))
    assert out.episodes == 1


def test_aux_object_target_is_the_normalized_object_state_and_only_trains(store, tmp_path):
    """``aux_object``: batches carry the normalized object state as a target, the encoder's head adds its
    loss in training, and the run is still conditioned on cameras + proprioception alone."""
    from dfmp.train.checkpoint import load_config
    from dfmp.train.inference import InferencePolicy
    from dfmp.train.networks.obs_encoder import ObsEncoder
    from dfmp.train.policies import make_policy
    from dfmp.train.policies.base import PolicyShapes

    ds = SequenceDataset(store, 2, 8, 4, cameras=("front",), aux_object=True)
    assert ds.obs_dim == N_JOINTS + 1 and ds.aux_dim == N_OBJ  # the target is not an input
    obs, _ = ds.train.batch(np.array([0, 5]))
    win = ds.train.sampler.windows(np.array([0, 5]))[:, :2]
    want = ds.normalizers["object_state"].normalize(ds.buffer.data["object_state"][win])
    np.testing.assert_allclose(obs[ObsEncoder.AUX_KEY].numpy(), want, atol=1e-6)
    assert float(obs[ObsEncoder.AUX_KEY].abs().max()) <= 1.0 + 1e-6

    shapes = PolicyShapes(N_JOINTS + 1, N_JOINTS + 1, 2, 8, 4, ("front",), (SIZE, SIZE))
    enc = {"backbone": "small_cnn", "crop_ratio": 1.0, "aux_dim": N_OBJ, "aux_weight": 2.0}
    policy = make_policy("dfmp", shapes, {"unet": {"down_dims": [16, 32]}, "vocab_size": 16, "obs_encoder": enc})
    policy.fit(ds.train.action_chunks())
    obs, action = ds.train.batch(np.arange(4))
    torch.manual_seed(0)
    with_aux = policy.compute_loss(obs, action)
    torch.manual_seed(0)
    without = policy.compute_loss({k: v for k, v in obs.items() if k != ObsEncoder.AUX_KEY}, action)
    cond, feats = policy.obs_encoder.encode(obs)
    head = float(2.0 * ((policy.obs_encoder.aux(feats).detach() - obs[ObsEncoder.AUX_KEY].reshape(-1, N_OBJ)) ** 2).mean())
    assert head > 0 and float(with_aux.detach()) == pytest.approx(float(without.detach()) + head, rel=1e-5)

    plain = SequenceDataset(store, 2, 8, 4, cameras=("front",))
    with pytest.raises(DatasetError, match="object_state"):
        SequenceDataset(write_replay(tmp_path / "noobj.zarr", ReplayBuffer(
            {k: v for k, v in plain.buffer.data.items() if k != "object_state"} | {"state": plain.buffer.data["state"][:, :7]},
            plain.buffer.episode_ends, plain.buffer.attrs)), 2, 8, 4, cameras=("front",), aux_object=True)

    from dataclasses import replace

    from dfmp.train import presets
    presets.PRESETS["_aux_test"] = replace(get_preset("vision_cpu"), aux_object=1.0, cameras=("front",))
    try:
        res = train(TrainConfig(dataset=store, out=str(tmp_path / "run"), preset="_aux_test", steps=2, batch_size=4,
                                device="cpu", progress=False, val_fraction=0.0))
    finally:
        del presets.PRESETS["_aux_test"]
    cfg = load_config(res.run_dir)
    assert cfg["policy_config"]["obs_encoder"]["aux_dim"] == N_OBJ and cfg["train"]["privileged"] is False
    assert [f["source"] for f in cfg["features"]] == ["proprioception", "camera"]
    chunk = InferencePolicy.load(res.run_dir, device="cpu").predict(
        {"state": np.zeros((2, N_JOINTS + 1)), "images/front": np.zeros((2, SIZE, SIZE, 3), np.uint8)})
    assert chunk.shape == (16, N_JOINTS + 1) and np.isfinite(chunk).all()


def test_spatial_softmax_temperature_sharpens_onto_the_strongest_cell():
    """τ → 0 puts each keypoint on its argmax cell (coordinates in [-1, 1], x then y); τ = 1 keeps the blur."""
    from dfmp.train.networks.obs_encoder import SpatialSoftmax

    ss = SpatialSoftmax(1, 1, learn_temperature=True)
    with torch.no_grad():
        ss.keypoints.weight.fill_(1.0)
        ss.keypoints.bias.zero_()
    feat = torch.zeros(1, 1, 5, 9)
    feat[0, 0, 1, 7] = 3.0  # row 1 of 5 -> y = -0.5, column 7 of 9 -> x = 0.75
    blur = ss(feat)[0].detach()
    with torch.no_grad():
        ss.log_temperature.fill_(-5.0)
    sharp = ss(feat)[0]
    assert sharp.tolist() == pytest.approx([0.75, -0.5], abs=1e-4)
    assert abs(float(blur[0])) < 0.5 and abs(float(blur[1])) < 0.5
    sharp.sum().backward()
    assert ss.log_temperature.grad is not None


def test_presets_use_the_linear_keypoint_head_and_older_configs_keep_theirs():
    """New camera runs: keypoints -> Linear with a learned temperature. A config without ``keypoint_head`` (a
    checkpoint from before it) builds the ReLU head with a fixed temperature, so its weights load as saved."""
    from dfmp.train.networks.obs_encoder import make_camera_encoder

    cfg = get_preset("vision_cpu").obs_encoder_config()
    assert cfg["keypoint_head"] == "linear"
    new = make_camera_encoder((SIZE, SIZE), cfg)
    old = make_camera_encoder((SIZE, SIZE), {k: v for k, v in cfg.items() if k != "keypoint_head"})
    assert "head.0.log_temperature" in new.state_dict() and "head.0.log_temperature" not in old.state_dict()
    assert isinstance(old.head[-1], torch.nn.ReLU) and not isinstance(new.head[-1], torch.nn.ReLU)
    assert set(old.state_dict()) == set(new.state_dict()) - {"head.0.log_temperature"}
    with pytest.raises(Exception, match="keypoint_head"):
        make_camera_encoder((SIZE, SIZE), {**cfg, "keypoint_head": "mlp"})
