"""`dfmp collect --fast` on a two-arm robot (panda_bimanual, cup_stack): 16-D actions, per-arm blocks, exact replay."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from dfmp.cli import build_app

runner = CliRunner()


def test_bimanual_fast_collect_export_and_replay(tmp_path: Path) -> None:
    import zarr

    from dfmp.robots.spec import get_robot_spec

    out = tmp_path / "run"
    r = runner.invoke(build_app(), ["collect", "--robot", "panda_bimanual", "--sim", "--task", "cup_stack", "--leader", "scripted",
                                    "--episodes", "1", "--out", str(out), "--fast", "--cameras", "none", "--max-seconds", "3.4",
                                    "--keep-failures"])
    assert r.exit_code == 0, r.output
    root = zarr.open_group(str(out / "dataset.zarr"), mode="r", zarr_format=2)
    assert root.attrs["n_arms"] == 2 and len(root.attrs["joint_names"]) == 14
    act, q, state = root["data/action"][:], root["data/robot_q"][:], root["data/state"][:]
    assert act.shape == (102, 16) and q.shape == (102, 14) and state.shape == (102, 14 + 2 + 14)
    # per arm block [q_arm (7), gripper]: each block follows its own arm's joints
    spec = get_robot_spec("panda_bimanual")
    q_cmd, g_cmd = spec.split_action(act)
    np.testing.assert_array_equal(q_cmd, np.concatenate([act[:, 0:7], act[:, 8:15]], axis=1))
    assert np.abs(q_cmd[:-1] - q[:-1]).max() < 0.5
    # by 3.4 s both arms have closed their grippers on their cups (commanded, then measured in the state)
    assert g_cmd[0].tolist() == [0.0, 0.0] and np.all(g_cmd[-1] > 0.9)
    assert np.all(state[-1, 14:16] > 0.2)  # the cup walls stop the fingers part-way
    ep = out / "episodes" / "episode_0000.mcap"
    r = runner.invoke(build_app(), ["replay", str(ep), "--robot", "panda_bimanual", "--sim"])
    assert r.exit_code == 0, r.output
    assert float(r.output.split("max joint error ")[1].split(" rad")[0]) < 1e-3
