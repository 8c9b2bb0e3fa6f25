"""Replay layout reader/writer, sequence windows with edge padding, normalizer, episode split, batches."""

import json

import numpy as np
import pytest
import torch

from dfmp.train.data.dataset import SequenceDataset, split_episodes
from dfmp.train.data.normalizer import MIN_FIT_RANGE, MinMaxNormalizer
from dfmp.train.data.replay import DatasetError, ReplayBuffer, load_replay, write_replay
from dfmp.train.data.sampler import SequenceSampler
from dfmp.train.data.synthetic import bimodal_buffer, mode_shares, write_bimodal
from dfmp.train.errors import TrainError


def test_windows_pad_at_edges_and_never_cross_episodes():
    ends = np.array([10, 25])
    s = SequenceSampler(ends, np.array([0, 1]), T_o=2, T_p=4, T_a=2)
    # per episode L - T_p + T_a + T_o - 1 windows: 10-4+2+2-1 = 9 and 15-4+2+2-1 = 14
    assert len(s) == 9 + 14
    win = s.windows(np.arange(len(s)))
    assert win[0].tolist() == [0, 0, 1, 2]            # first obs frame repeated (pad before)
    assert win[8].tolist() == [7, 8, 9, 9]            # last window: pad after
    assert win[9].tolist() == [10, 10, 11, 12]        # second episode starts fresh
    for row in win:
        assert (row < 10).all() or (row >= 10).all()
    # every executed action (rows T_o-1 .. T_o-1+T_a) is real, not padding, at least once per step
    executed = {int(v) for row in win for v in row[1:3]}
    assert executed == set(range(25))


def test_sampler_skips_episodes_too_short_and_checks_indices():
    s = SequenceSampler(np.array([2, 20]), np.array([0, 1]), T_o=1, T_p=8, T_a=1)
    assert (s.table[:, 1] == 2).all()
    with pytest.raises(TrainError, match="episode indices"):
        SequenceSampler(np.array([5]), np.array([1]), 1, 2, 1)


def test_normalizer_maps_range_to_unit_interval_and_back():
    rng = np.random.default_rng(0)
    data = np.concatenate([rng.uniform(-3, 5, (100, 2)), np.full((100, 1), 7.0)], axis=1).astype(np.float32)
    norm = MinMaxNormalizer.fit(data)
    x = norm.normalize(data)
    assert x[:, :2].min() == pytest.approx(-1) and x[:, :2].max() == pytest.approx(1)
    assert np.all(x[:, 2] == 0)                              # constant feature -> 0 ...
    np.testing.assert_allclose(norm.unnormalize(x), data, atol=1e-5)   # ... and back to its value
    t = torch.from_numpy(data)
    torch.testing.assert_close(norm.unnormalize(norm.normalize(t)), t, atol=1e-5, rtol=0)
    again = MinMaxNormalizer.from_json(json.loads(json.dumps(norm.to_json())))
    np.testing.assert_array_equal(again.normalize(data), x)
    with pytest.raises(TrainError, match="NaN"):
        MinMaxNormalizer.fit(np.array([[np.nan]]))
    with pytest.raises(TrainError, match="last dimension 3"):
        norm.normalize(np.zeros((2, 4)))


def test_normalizer_widens_a_range_that_is_only_noise():
    """A joint the demonstrations never turned (range 5e-6 rad) must not turn 1e-4 rad of tracking error
    into a normalized value of 40: fit widens it to MIN_FIT_RANGE around its centre."""
    rng = np.random.default_rng(0)
    data = np.stack([rng.uniform(-1, 1, 500), -1.5708 + rng.uniform(0, 5e-6, 500)], axis=1)
    norm = MinMaxNormalizer.fit(data)
    np.testing.assert_allclose(norm.max.numpy() - norm.min.numpy(), [np.ptp(data[:, 0]), MIN_FIT_RANGE], rtol=1e-4)
    x = norm.normalize(data)
    assert np.abs(x).max() <= 1.0 + 1e-6
    off = norm.normalize(np.array([[0.0, -1.5708 + 1e-4]]))
    assert abs(off[0, 1]) < 0.05
    raw = MinMaxNormalizer.fit(data, min_range=0.0)
    assert abs(raw.normalize(np.array([[0.0, -1.5708 + 1e-4]]))[0, 1]) > 30   # what the raw range did


def test_split_is_by_episode_disjoint_and_seeded():
    tr, va = split_episodes(20, 0.2, seed=3)
    assert len(va) == 4 and not set(tr) & set(va) and set(tr) | set(va) == set(range(20))
    assert np.array_equal(split_episodes(20, 0.2, seed=3)[1], va)
    assert split_episodes(1, 0.2, 0)[1].size == 0
    with pytest.raises(TrainError, match="val_fraction"):
        split_episodes(10, 1.0, 0)


def test_store_is_zarr_format_2_and_round_trips(tmp_path):
    buf = bimodal_buffer(episodes=4, length=10, image_size=(16, 16))
    path = write_replay(tmp_path / "d.zarr", buf)
    assert (path / ".zgroup").exists() and (path / "data" / "action" / ".zarray").exists()
    back = load_replay(path)
    assert back.attrs["format_version"] == 1 and back.attrs["robot"] == "point2d"
    np.testing.assert_array_equal(back.episode_ends, [10, 20, 30, 40])
    for key in buf.data:
        np.testing.assert_array_equal(back.data[key], buf.data[key])
    assert back.cameras == ("front",)


def test_reader_refuses_malformed_stores(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_replay(tmp_path / "nope.zarr")
    with pytest.raises(DatasetError, match="strictly increasing"):
        ReplayBuffer({"a": np.zeros(4)}, np.array([2, 2, 4]))
    with pytest.raises(DatasetError, match="rows but episode_ends"):
        ReplayBuffer({"a": np.zeros(5)}, np.array([2, 4]))
    path = write_bimodal(tmp_path / "d.zarr", episodes=2, length=10)
    with pytest.raises(DatasetError, match="images_wrist"):
        SequenceDataset(path, 2, 4, 2, cameras=("wrist",))


def test_dataset_batches_are_normalized_windows(tmp_path):
    path = write_bimodal(tmp_path / "d.zarr", episodes=10, length=20, image_size=(16, 16))
    ds = SequenceDataset(path, T_o=2, T_p=8, T_a=4, cameras=("front",), val_fraction=0.2, seed=0)
    per_episode = 20 - 8 + 4 + 2 - 1  # L - T_p + T_a + T_o - 1 windows
    assert len(ds.train) == 8 * per_episode and len(ds.val) == 2 * per_episode
    obs, action = ds.train.random_batch(5, torch.Generator().manual_seed(0))
    assert obs["state"].shape == (5, 2, 2) and obs["state"].dtype == torch.float32
    assert obs["images/front"].shape == (5, 2, 16, 16, 3) and obs["images/front"].dtype == torch.uint8
    assert action.shape == (5, 8, 2)
    assert action.abs().max() <= 1.0 + 1e-6
    # in the bimodal data action_k = state_{k+1}: check it through both normalizers
    state = ds.normalizers["state"].unnormalize(obs["state"].numpy())
    act = ds.normalizers["action"].unnormalize(action.numpy())
    np.testing.assert_allclose(act[:, 0, 0] >= state[:, 0, 0], True)
    chunks = ds.train.action_chunks()
    assert chunks.shape == (len(ds.train), 8, 2)


def test_mode_shares_classifies_true_modes():
    buf = bimodal_buffer(episodes=4, length=32, noise=0.0)
    a = buf.data["action"].reshape(4, 32, 2)[:, :16]
    assert mode_shares(a) == {"up": 0.5, "down": 0.5, "between": 0.0}
    assert mode_shares(np.zeros((10, 16, 2)))["between"] == 1.0


def test_reader_ignores_rows_of_an_uncommitted_episode(tmp_path):
    """A writer that crashed mid-append leaves extra rows (and maybe a torn end at 0): the reader
    sees the committed episodes only, never a partial one."""
    import zarr

    from dfmp.train.data.replay import load_replay

    root = zarr.open_group(str(tmp_path / "torn.zarr"), mode="w", zarr_format=2)
    data = root.require_group("data")
    data.create_array("action", data=np.arange(14, dtype=np.float32).reshape(7, 2))
    data.create_array("state", data=np.arange(7, dtype=np.float32).reshape(7, 1))
    meta = root.require_group("meta")
    meta.create_array("episode_ends", data=np.array([2, 5, 0], dtype=np.int64))  # third end torn
    buf = load_replay(tmp_path / "torn.zarr")
    assert buf.episode_ends.tolist() == [2, 5]
    assert buf.data["action"].shape == (5, 2) and buf.data["state"][-1, 0] == 4
