"""`dfmp demo --vision` end to end at toy size: real collection with front + wrist cameras, a camera DFMP
trained for a few steps on cameras + proprioception, one lock-step episode, the live hook, report.json."""

import json

import pytest
import zarr

pytestmark = pytest.mark.slow


def test_vision_demo_collects_cameras_trains_without_object_state_and_reports(tmp_path):
    from dfmp.deploy.demo import LIVE_KEYS, run_demo, vision_config
    from dfmp.train.presets import get_preset

    preset = get_preset("vision_cpu")
    report = run_demo(vision_config(out=tmp_path, episodes=2, eval_episodes=1, steps=2, live_episodes=1))
    data = zarr.open_group(str(tmp_path / "data" / "dataset.zarr"), mode="r")
    for cam in preset.cameras:
        assert data["data"][f"images_{cam}"].shape[1:] == (*preset.image_size, 3)
    assert report == json.loads((tmp_path / "report.json").read_text())
    assert [f["source"] for f in report["features"]] == ["proprioception", "camera", "camera"]  # no object state
    assert report["cameras"] == list(preset.cameras) and report["preset"] == "vision_cpu"
    assert report["episodes"] == 1 and 0.0 <= report["success_rate"] <= 1.0
    assert report["train_wall_s"] > 0 and report["inference_ms_p50"] > 0
    live = report["live"]
    if live["status"] == "ran":  # once `dfmp deploy --sim --episodes` exists: its figures, as it printed them
        assert report["live_success_rate"] is not None
    else:  # never an estimate in place of a live run
        assert live["status"].startswith(("not run", "failed")) and all(report[k] is None for k in LIVE_KEYS)
