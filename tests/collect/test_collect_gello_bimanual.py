"""One Gello per arm: two Dynamixel protocol emulators, two ports, two calibration files, one 16-D leader."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("dynamixel_sdk")

from typer.testing import CliRunner  # noqa: E402

from dfmp.cli import build_app  # noqa: E402
from dfmp.collect.errors import LeaderError  # noqa: E402
from dfmp.collect.leaders import make_leader  # noqa: E402
from dfmp.collect.leaders.dxl_emulator import DynamixelEmulator, gello_pose_ticks  # noqa: E402
from dfmp.collect.leaders.gello import GelloLeader, arm_configs  # noqa: E402
from dfmp.collect.leaders.gello_config import GelloConfig, user_config_path  # noqa: E402
from dfmp.robots.spec import get_robot_spec  # noqa: E402

ROBOT = "panda_bimanual"


@pytest.fixture
def config_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("DFMP_CONFIG_DIR", str(tmp_path))
    return tmp_path


def read(leader: GelloLeader):
    """One reading; a read that timed out is retried (the in-process emulator threads and the SDK's polling
    share the GIL, so a busy machine can miss the SDK's packet timeout; the leader node skips such a cycle too)."""
    for _ in range(4):
        try:
            return leader.read()
        except LeaderError as e:
            if "no status packet" not in str(e).lower():
                raise
    return leader.read()


def poses() -> tuple[np.ndarray, np.ndarray]:
    spec = get_robot_spec(ROBOT)
    left, right = spec.q_home[:7].copy(), spec.q_home[7:].copy()
    left[0], right[0] = 0.3, -0.5  # the two arms apart, so a crossed port shows
    return left, right


def test_two_buses_read_as_one_leader_each_arm_from_its_own_port(config_dir) -> None:
    cl, cr = arm_configs(ROBOT)
    assert (cl.arm, cr.arm) == ("left", "right") and cl.ids == cr.ids  # the same servo ids, on separate buses
    ql, qr = poses()
    tl, tr = gello_pose_ticks(cl, ql), gello_pose_ticks(cr, qr)
    tr[cr.gripper.id] = cr.gripper.closed_ticks  # the right trigger pulled
    with DynamixelEmulator(tl, baud=cl.baud) as el, DynamixelEmulator(tr, baud=cr.baud) as er:
        leader = make_leader("gello", **GelloLeader.options(ROBOT, "any", f"left={el.port},right={er.port}"))
        with leader:
            r = read(leader)
            assert leader.n_joints == 14 and leader.n_grippers == 2
            np.testing.assert_allclose(r.q, np.r_[ql, qr], atol=2e-3)  # one tick is 1.5 mrad
            np.testing.assert_allclose(r.gripper, [0.0, 1.0])
            er.set_position(cr.ids[0], tr[cr.ids[0]] + 2048)  # the right base turns by pi
            r2 = read(leader)
            assert r2.q[7] == pytest.approx(qr[0] + cr.signs[0] * np.pi, abs=2e-3) and r2.q[0] == pytest.approx(r.q[0])
            assert leader.reads >= 2 and all(b.reads >= 2 for b in leader.buses)
        with GelloLeader(ROBOT, {"left": er.port, "right": el.port}) as crossed:  # ports swapped: so are the arms
            np.testing.assert_allclose(read(crossed).q, np.r_[r2.q[7:], r2.q[:7]], atol=1e-12)


def test_a_silent_bus_is_named_and_counted(config_dir) -> None:
    cl, cr = arm_configs(ROBOT)
    ql, qr = poses()
    with DynamixelEmulator(gello_pose_ticks(cl, ql), baud=cl.baud) as el, \
            DynamixelEmulator(gello_pose_ticks(cr, qr), baud=cr.baud) as er, \
            GelloLeader(ROBOT, f"left={el.port},right={er.port}") as leader:
        er.unplug(3)
        with pytest.raises(LeaderError, match=f"on {er.port}: no answer from Dynamixel id\\(s\\) \\[[0-9, ]*3\\]"):
            leader.read()
        assert leader.errors == 1


def test_ports_are_one_per_arm(config_dir) -> None:
    for port, msg in (("left=/dev/a", r"no --port for \['right'\]"), ("/dev/a", "ARM=VALUE"),
                      ("left=/dev/a,right=/dev/a", "same --port")):
        with pytest.raises(LeaderError, match=msg):
            GelloLeader(ROBOT, port)
    with pytest.raises(LeaderError, match=r"has arms \['left', 'right'\].*--arm left"):
        GelloConfig.load(ROBOT)


def test_calibrate_one_arm_into_its_own_file(config_dir) -> None:
    cl, cr = arm_configs(ROBOT)
    runner = CliRunner()
    # the left Gello held in its calibration pose, its servos mounted a quarter turn off on joints 1 and 4
    ticks = gello_pose_ticks(cl, np.asarray(cl.calibration_pose_rad))
    for j in (0, 3):
        ticks[cl.ids[j]] += 1024
    with DynamixelEmulator(ticks, baud=cl.baud) as emu:
        r = runner.invoke(build_app(), ["calibrate", "gello", "--robot", ROBOT, "--arm", "left", "--port", emu.port,
                                        "--yes", "--no-gripper"])
    assert r.exit_code == 0, r.output
    path = user_config_path(ROBOT, "left")
    assert path.name == "panda_bimanual.left.json" and path.exists()
    saved = json.loads(path.read_text())
    assert saved["arm"] == "left" and saved["notes"]["status"].startswith("calibrated")
    offsets = np.asarray(GelloConfig.load(ROBOT, "left").offsets_rad)
    np.testing.assert_allclose(offsets[[0, 3]], [np.pi / 2, np.pi / 2], atol=1e-9)
    assert GelloConfig.load(ROBOT, "right").offsets_rad == cr.offsets_rad  # the right arm keeps its own file (none yet)
    r = runner.invoke(build_app(), ["calibrate", "gello", "--robot", ROBOT, "--port", "/dev/null", "--yes"])
    assert r.exit_code == 2 and "has arms ['left', 'right']" in r.output


def test_live_bimanual_collect_with_two_emulated_gellos(tmp_path, config_dir, monkeypatch) -> None:
    """Two Gello buses (emulator processes) -> one leader node -> teleop -> a kinematic panda_bimanual robot node
    (the composite's layout: 14 joints, 2 grippers) -> a recorded 16-D episode."""
    from dfmp.collect.episode import read_episode
    from dfmp.collect.leaders.dxl_emulator import emulated_gello
    from dfmp.collect.mcap_schemas import Stream
    from dfmp.collect.session import CollectConfig, run_collect

    monkeypatch.setenv("DFMP_RUNTIME_DIR", str(tmp_path / "bus"))  # a private bus
    (tmp_path / "bus").mkdir(mode=0o700)
    spec = get_robot_spec(ROBOT)
    with emulated_gello(ROBOT) as emu:  # both Gellos held at the follower's home pose
        assert emu.port.startswith("left=/dev/") and ",right=/dev/" in emu.port
        c = CollectConfig(robot=ROBOT, leader="gello", port=emu.port, episodes=1, out=tmp_path / "run", fast=False,
                          sim=False, driver="kinematic", cameras=(), max_seconds=1.5)
        rep = run_collect(c)
    assert rep.kept == 1
    ep = read_episode(tmp_path / "run" / "episodes" / "episode_0000.mcap", cameras=False)
    lead = ep.streams[Stream.LEADER]
    assert len(lead) >= 5 and lead[-1].position.shape == (14,) and lead[-1].gripper.shape == (2,)
    np.testing.assert_allclose(lead[-1].position, spec.q_home, atol=2e-3)
    assert len(ep.streams[Stream.COMMAND]) >= 5 and ep.streams[Stream.STATE][-1].names == spec.joint_names
    assert set(json.loads(ep.metadata.calibration)) == {"left", "right"}  # one calibration per arm
