"""LeRobotDataset v3.0 out and in: the lerobot library loads an export with its frames, an import of a
dataset the library wrote itself trains, zarr -> LeRobot -> zarr keeps state and action exactly."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dfmp.cli import build_app
from dfmp.collect.errors import ExportError
from dfmp.train.data.replay import load_replay

lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset", reason="the lerobot library is not installed (make setup-lerobot)")
LeRobotDataset = lerobot_dataset.LeRobotDataset

torch.set_num_threads(1)


def _torchcodec_works() -> bool:
    try:
        import torchcodec.decoders  # noqa: F401  loads FFmpeg's shared libraries
    except Exception:
        return False
    return True


needs_decoder = pytest.mark.skipif(not _torchcodec_works(), reason="torchcodec cannot load FFmpeg's libraries (make setup-lerobot)")


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR [dB] of uint8 images over all their pixels."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two short scripted pick_place episodes (UR5 sim, lock-step) with two 96x96 cameras, as a zarr dataset."""
    from dfmp.collect.session import CollectConfig, run_collect

    out = tmp_path_factory.mktemp("pp")
    run_collect(CollectConfig(episodes=2, out=out, cameras=("front", "wrist"), max_seconds=1.5, keep_failures=True), progress=False)
    return out / "dataset.zarr"


@pytest.fixture(scope="module")
def exported(recorded, tmp_path_factory):
    from dfmp.collect.lerobot import export_lerobot

    root = tmp_path_factory.mktemp("lr") / "pp_lerobot"
    export_lerobot(recorded, root, repo_id="dfmp/pp_lerobot", task="put the block into the bin")
    return root


@needs_decoder
def test_lerobot_loads_an_export_with_fps_features_episodes_tasks_and_the_source_frames(recorded, exported):
    src = load_replay(recorded)
    ds = LeRobotDataset("dfmp/pp_lerobot", root=exported)
    assert ds.fps == 30 and ds.num_episodes == 2 and ds.num_frames == src.n_steps
    feats = ds.meta.features
    joints = list(src.attrs["joint_names"])
    assert feats["action"]["names"] == [*joints, "gripper"]
    assert feats["observation.state"]["names"][:7] == [*joints, "gripper"]
    assert feats["observation.state"]["shape"] == (src.data["state"].shape[1],)
    assert ds.meta.video_keys == ["observation.images.front", "observation.images.wrist"]
    assert feats["observation.images.front"]["info"]["video.codec"] == "av1"
    assert list(ds.meta.tasks.index) == ["put the block into the bin"]
    eps = ds.meta.episodes
    assert list(eps["dataset_to_index"]) == src.episode_ends.tolist()
    assert list(eps["dataset_from_index"]) == src.episode_starts.tolist()
    cams = {c: np.zeros_like(src.data[f"images_{c}"]) for c in ("front", "wrist")}
    for i in range(len(ds)):
        item = ds[i]
        assert np.array_equal(item["observation.state"].numpy(), src.data["state"][i])
        assert np.array_equal(item["action"].numpy(), src.data["action"][i])
        assert int(item["dfmp.timestamp_ns"]) == int(src.data["timestamp_ns"][i])  # the raw stamp beside the grid
        ep = int(np.searchsorted(src.episode_ends, i, side="right"))
        assert int(item["episode_index"]) == ep and item["task"] == "put the block into the bin"
        assert float(item["timestamp"]) == pytest.approx((i - src.episode_starts[ep]) / 30, abs=1e-6)
        for c in cams:
            cams[c][i] = (item[f"observation.images.{c}"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    for c, got in cams.items():
        assert psnr(got, src.data[f"images_{c}"]) >= 35.0, c


@needs_decoder
def test_zarr_to_lerobot_to_zarr_keeps_state_action_and_stamps_exactly(recorded, exported, tmp_path):
    from dfmp.collect.lerobot import import_lerobot

    rep = import_lerobot(exported, tmp_path / "back.zarr")
    src, back = load_replay(recorded), load_replay(tmp_path / "back.zarr")
    assert np.array_equal(back.episode_ends, src.episode_ends)
    assert set(back.data) == set(src.data)
    for key, arr in src.data.items():
        if key.startswith("images_"):
            assert back.data[key].shape == arr.shape and psnr(back.data[key], arr) >= 35.0, key
        else:
            assert back.data[key].dtype == arr.dtype and np.array_equal(back.data[key], arr), key
    for key in ("robot", "joint_names", "n_arms", "action_space"):
        assert back.attrs[key] == src.attrs[key]
    assert back.attrs["control_hz"] == 30.0 and rep.episodes == 2


def _library_written(root, episodes=3, length=40):
    """A Push-T-like dataset made by the lerobot library's own writer: 2-D state and action, one 64x64 camera."""
    feats = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "observation.images.top": {"dtype": "video", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
    }
    ds = LeRobotDataset.create("lab/pusht_like", fps=10, features=feats, root=root, robot_type="pusht")
    rng = np.random.default_rng(0)
    states = []
    for ep in range(episodes):
        pos = rng.uniform(0, 1, 2).astype(np.float32)
        for _ in range(length):
            act = np.clip(pos + rng.normal(0, 0.05, 2), 0, 1).astype(np.float32)
            img = np.full((64, 64, 3), 30, np.uint8)
            r, c = int(pos[1] * 56), int(pos[0] * 56)
            img[r : r + 8, c : c + 8] = (220, 120, 40)  # a square that moves with the state
            ds.add_frame({"observation.state": pos.copy(), "action": act, "observation.images.top": img,
                          "task": f"push the T {ep % 2}"})
            states.append(pos.copy())
            pos = act
        ds.save_episode()
    ds.finalize()
    return np.stack(states)


@needs_decoder
def test_a_dataset_written_by_lerobot_imports_and_trains(tmp_path):
    from dfmp.train.trainer import TrainConfig, train

    states = _library_written(tmp_path / "pusht")
    runner = CliRunner()
    res = runner.invoke(build_app(), ["dataset", "import", "--format", "lerobot", str(tmp_path / "pusht"), "--out", str(tmp_path / "p.zarr")])
    assert res.exit_code == 0, res.output
    buf = load_replay(tmp_path / "p.zarr")
    assert buf.episode_ends.tolist() == [40, 80, 120]
    assert np.array_equal(buf.data["state"], states)
    assert buf.data["images_top"].shape == (120, 64, 64, 3)
    assert buf.attrs["robot"] == "pusht" and buf.attrs["control_hz"] == 10.0
    assert sorted(buf.attrs["task"]) == ["push the T 0", "push the T 1"]
    result = train(TrainConfig(dataset=str(tmp_path / "p.zarr"), out=str(tmp_path / "run"), policy="dfmp", preset="tiny",
                               steps=3, cameras=("top",), progress=False))
    assert result.step == 3


def test_cli_errors_are_one_line_without_traceback(recorded, exported, tmp_path):
    runner = CliRunner()
    app = build_app()
    cases = [
        (["dataset", "export", str(recorded), "--format", "parquet", "--out", str(tmp_path / "x")], "--format must be one of zarr, lerobot"),
        (["dataset", "export", str(recorded), "--format", "lerobot", "--out", str(exported)], "already exists"),
        (["dataset", "export", str(tmp_path / "none"), "--format", "lerobot", "--out", str(tmp_path / "y")], "does not exist"),
        (["dataset", "import", str(recorded), "--out", str(tmp_path / "z.zarr")], "not a LeRobot dataset"),
        (["dataset", "import", str(exported), "--format", "rlds", "--out", str(tmp_path / "z.zarr")], "--format must be lerobot"),
        (["dataset", "import", str(exported), "--image-size", "big", "--out", str(tmp_path / "z.zarr")], "--image-size must look like"),
    ]
    for args, msg in cases:
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert msg in res.output and "Traceback" not in res.output, res.output
        assert res.output.strip().count("\n") == 0, res.output  # one line


def test_an_export_from_mcap_episodes_goes_through_the_zarr_resampler(recorded, tmp_path):
    runner = CliRunner()
    res = runner.invoke(build_app(), ["dataset", "export", str(recorded.parent / "episodes"), "--format", "lerobot",
                                      "--out", str(tmp_path / "from_mcap"), "--image-size", "none"])
    assert res.exit_code == 0, res.output
    meta = lerobot_dataset.LeRobotDatasetMetadata("dfmp/from_mcap", root=tmp_path / "from_mcap")
    assert meta.total_frames == load_replay(recorded).n_steps and meta.video_keys == []


def test_without_the_library_the_error_says_how_to_install_it(recorded, tmp_path, monkeypatch):
    from dfmp.collect.lerobot import export_lerobot

    monkeypatch.setitem(sys.modules, "lerobot.datasets", None)  # what an absent package looks like to import
    with pytest.raises(ExportError, match="make setup-lerobot"):
        export_lerobot(recorded, tmp_path / "x")
