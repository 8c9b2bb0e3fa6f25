"""collect's CLI commands end to end (calibrate against the emulator, recover, dataset export/info)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dfmp.cli import build_app

sys.path.insert(0, str(Path(__file__).parent))
from _collect_fixtures import NAMES, command, state  # noqa: E402

runner = CliRunner()


def test_calibrate_gello_against_the_emulator(tmp_path: Path) -> None:
    pytest.importorskip("dynamixel_sdk")
    from dfmp.collect.leaders.dxl_emulator import DynamixelEmulator
    from dfmp.collect.leaders.gello_config import GelloConfig

    cfg = GelloConfig.load("ur5")
    pose = np.array(cfg.calibration_pose_rad)
    true_off = np.array([1, 0, -1, 2, 0, 1]) * math.pi / 2
    ticks = np.round((pose * np.array(cfg.signs) + true_off) * 2048 / math.pi).astype(int)
    servos = {i: int(t) for i, t in zip(cfg.ids, ticks, strict=True)} | {cfg.gripper.id: 2000}
    out = tmp_path / "ur5.json"
    with DynamixelEmulator(servos) as emu:
        r = runner.invoke(build_app(), ["calibrate", "gello", "--robot", "ur5", "--port", emu.port, "--baud", "1000000", "--out", str(out), "--yes"])
    assert r.exit_code == 0, r.output
    saved = json.loads(out.read_text())
    np.testing.assert_allclose(saved["offsets_rad"], true_off, atol=1e-9)
    r = runner.invoke(build_app(), ["calibrate", "gello", "--robot", "ur5", "--port", str(tmp_path / "nope"), "--yes"])
    assert r.exit_code == 2 and "cannot open serial port" in r.output


def test_recover_and_dataset_commands(tmp_path: Path) -> None:
    from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder

    eps = tmp_path / "episodes"
    for e in range(2):
        rec = EpisodeRecorder(eps / f"episode_{e:04d}.mcap", EpisodeMetadata(robot="ur5", task="t", joint_names=NAMES))
        for k in range(60):
            t = k * 10_000_000
            rec.write(state(t, np.full(6, k * 0.01)))
            rec.write(command(t, np.full(6, k * 0.01 + e)))
        rec.close()
    app = build_app()
    r = runner.invoke(app, ["recover", str(eps / "episode_0000.mcap")])
    assert r.exit_code == 0 and "left as it is" in r.output, r.output
    r = runner.invoke(app, ["dataset", "export", str(eps), "--out", str(tmp_path / "d.zarr"), "--image-size", "none"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["dataset", "info", str(tmp_path / "d.zarr"), "--plot", str(tmp_path / "a.png")])
    assert r.exit_code == 0, r.output
    assert "episodes: 2" in r.output and "data/action: (36, 7)" in r.output and (tmp_path / "a.png").exists()
    r = runner.invoke(app, ["dataset", "info", str(tmp_path / "missing.zarr")])
    assert r.exit_code == 2 and "not a zarr" in r.output
    r = runner.invoke(app, ["recover", str(tmp_path / "missing.mcap")])
    assert r.exit_code == 2 and "no such file" in r.output


def test_ports_lists_or_says_none() -> None:
    r = runner.invoke(build_app(), ["ports"])
    assert r.exit_code == 0 and r.output.strip()


def test_dataset_export_reports_partial_and_already_exported_episodes(tmp_path: Path) -> None:
    from dfmp.collect.recorder import EpisodeMetadata, EpisodeRecorder

    eps = tmp_path / "episodes"
    for e in range(2):
        rec = EpisodeRecorder(eps / f"episode_{e:04d}.mcap", EpisodeMetadata(robot="ur5", task="t", joint_names=NAMES))
        for k in range(60):
            rec.write(state(k * 10_000_000, np.full(6, k * 0.01)))
            rec.write(command(k * 10_000_000, np.full(6, k * 0.01 + e)))
        if e == 1:  # crashed: flushed, never closed, then recovered
            rec.flush()
            rec.abort()
        else:
            rec.close()
    app = build_app()
    assert runner.invoke(app, ["recover", str(eps / "episode_0001.mcap")]).exit_code == 0
    export = ["dataset", "export", str(eps), "--out", str(tmp_path / "d.zarr"), "--image-size", "none"]
    r = runner.invoke(app, export)
    assert r.exit_code == 0, r.output
    assert "skipped 1 partial episode(s)" in r.output and "episode_0001.mcap" in r.output and "--include-partial" in r.output
    assert "+1 episodes" in r.output
    r = runner.invoke(app, [*export, "--include-partial"])
    assert r.exit_code == 0, r.output
    assert "skipped 1 file(s) already in the dataset: episode_0000.mcap" in r.output and "+1 episodes" in r.output
    r = runner.invoke(app, export)
    assert "skipped 2 file(s) already in the dataset" in r.output and "+0 episodes" in r.output
