"""`dfmp collect --fast` on a two-arm robot (panda_bimanual, cup_stack): 16-D actions, per-arm blocks, exact replay."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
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

    # the same episode as end-effector actions: per arm the TCP pose its joint target reaches, and its gripper
    ee = tmp_path / "ee.zarr"
    r = runner.invoke(build_app(), ["dataset", "export", str(out / "episodes"), "--out", str(ee), "--image-size", "none",
                                    "--action-space", "ee"])
    assert r.exit_code == 0, r.output
    eroot = zarr.open_group(str(ee), mode="r", zarr_format=2)
    a_ee = eroot["data/action"][:]
    assert eroot.attrs["action_space"] == "ee" and root.attrs["action_space"] == "joint" and a_ee.shape == (102, 16)
    from dfmp.robots.kinematics import Kinematics

    kin = Kinematics(spec)
    for i in (0, 50, 101):
        pose = kin.fk(q_cmd[i].astype(np.float64))
        for k in range(2):
            block = a_ee[i, 8 * k : 8 * k + 8]
            np.testing.assert_allclose(block[:3], pose[k, :3], atol=1e-5)
            assert abs(abs(float(np.dot(block[3:7], pose[k, 3:]))) - 1.0) < 1e-5  # the same rotation
            assert block[7] == g_cmd[i, k]
    home = kin.fk(spec.q_home)[:, 3:]
    for k in range(2):  # every quaternion on its arm's home side: no sign flips for a policy to learn
        assert np.all(a_ee[:, 8 * k + 3 : 8 * k + 7] @ home[k] > 0)
    r = runner.invoke(build_app(), ["dataset", "export", str(out / "episodes"), "--out", str(tmp_path / "mixed.zarr"),
                                    "--image-size", "none", "--action-space", "nope"])
    assert r.exit_code == 2 and "action_space must be one of joint, ee" in r.output
    from dfmp.collect.errors import ExportError
    from dfmp.collect.export import DatasetWriter

    with pytest.raises(ExportError, match="holds action_space='joint'; cannot add episodes with action_space='ee'"):
        DatasetWriter(out / "dataset.zarr", {"robot": "panda_bimanual", "action_space": "ee"})
