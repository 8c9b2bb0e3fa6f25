"""Gello leader through the real dynamixel-sdk against the protocol 2.0 emulator on a pty."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

dynamixel_sdk = pytest.importorskip("dynamixel_sdk")

from dfmp.collect.errors import LeaderError  # noqa: E402
from dfmp.collect.leaders import GelloLeader, make_leader  # noqa: E402
from dfmp.collect.leaders.dxl_emulator import DynamixelEmulator, build_packet, crc16, stuff, unstuff  # noqa: E402
from dfmp.collect.leaders.gello import calibrate_gello  # noqa: E402
from dfmp.collect.leaders.gello_config import GelloConfig, GripperConfig, calibrate_offsets  # noqa: E402


def _sdk_crc(data: bytes) -> int:
    return dynamixel_sdk.PacketHandler(2.0).updateCRC(0, list(data), len(data))


def test_crc_matches_the_sdk_table() -> None:
    rng = np.random.default_rng(0)
    for n in (1, 7, 64, 300):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc16(data) == _sdk_crc(data)
    # a known packet from the ROBOTIS e-manual: ping id 1 -> CRC 0x4E19
    assert crc16(bytes.fromhex("FFFFFD0001030001")) == 0x4E19


def test_stuffing_round_trip_and_length() -> None:
    body = bytes([0x55, 0x00, 0xFF, 0xFF, 0xFD, 0x01, 0xFF, 0xFF, 0xFD, 0xFD])
    s = stuff(body)
    assert s == bytes([0x55, 0x00, 0xFF, 0xFF, 0xFD, 0xFD, 0x01, 0xFF, 0xFF, 0xFD, 0xFD, 0xFD])
    assert unstuff(s) == body
    pkt = build_packet(1, 0x55, bytes([0xFF, 0xFF, 0xFD, 0x00]), error=0)
    assert pkt[5] | pkt[6] << 8 == len(pkt) - 7  # length counts the stuffed body + CRC


def _config(n: int = 7, gripper: bool = True) -> GelloConfig:
    return GelloConfig(
        robot="test",
        ids=tuple(range(1, n + 1)),
        signs=(1, -1, 1, 1, -1, 1, 1)[:n],
        offsets_rad=(0.0, math.pi / 2, math.pi, 0.0, -math.pi / 2, 0.0, 2 * math.pi)[:n],
        calibration_pose_rad=(0.0,) * n,
        gripper=GripperConfig(n + 1, 1000, 1500) if gripper else None,
        baud=1_000_000,
    )


def test_reads_emulated_servos_with_offsets_signs_and_gripper() -> None:
    cfg = _config()
    rng = np.random.default_rng(1)
    ticks = rng.integers(-3000, 6000, cfg.n_joints)
    positions = {i: int(t) for i, t in zip(cfg.ids, ticks, strict=True)}
    positions[cfg.gripper.id] = 1250
    with DynamixelEmulator(positions, baud=cfg.baud) as emu, GelloLeader(cfg, emu.port) as leader:
        r = leader.read()
        expected = (ticks * math.pi / 2048 - np.array(cfg.offsets_rad)) * np.array(cfg.signs)
        np.testing.assert_allclose(r.q, expected, atol=1e-12)
        np.testing.assert_allclose(r.gripper, [0.5])
        # torque was switched off on every servo (a WRITE went through the SDK)
        assert all(emu.read_u8(i, 64) == 0 for i in cfg.all_ids)
        # the reading follows the servos, including a stuffed byte pattern (0xFDFFFF.. ticks)
        emu.set_position(1, 0x00FDFFFF)
        emu.set_position(cfg.gripper.id, 9999)
        r2 = leader.read()
        assert r2.q[0] == pytest.approx(0x00FDFFFF * math.pi / 2048)
        assert r2.gripper[0] == 1.0
        assert r2.stamp_ns >= r.stamp_ns
        assert emu.crc_errors == 0


def test_the_sdk_waits_for_an_answer_on_the_wire_instead_of_polling_the_port() -> None:
    """dynamixel-sdk opens its port non-blocking and loops on ``readPort`` until a packet is in; with wire
    time emulated (an answer takes ~0.2 ms at 1 Mbaud) that loop used to spin thousands of times per reading.
    The leader makes each read wait for its bytes: a handful of port reads per servo answer, counted."""
    cfg = _config()
    positions = {i: 100 * i for i in cfg.all_ids}
    with DynamixelEmulator(positions, baud=cfg.baud, emulate_timing=True) as emu, GelloLeader(cfg, emu.port) as leader:
        port = leader.buses[0]._port
        calls = [0]
        read = port.readPort

        def counted(length: int):
            calls[0] += 1
            return read(length)

        port.readPort = counted
        for _ in range(20):
            leader.read()
    answers = 20 * len(cfg.all_ids)
    assert calls[0] <= 4 * answers, f"{calls[0]} port reads for {answers} servo answers: the receive loop polls"


def test_missing_servo_is_named() -> None:
    cfg = _config(3, gripper=False)
    with DynamixelEmulator({1: 0, 3: 0}) as emu:
        with pytest.raises(LeaderError, match=r"id\(s\) \[2\]"):
            GelloLeader(cfg, emu.port).connect()


def test_calibration_finds_quarter_turn_offsets() -> None:
    cfg = _config(6, gripper=False)
    pose = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
    true_off = np.array([0, 1, -2, 4, 3, -1]) * (math.pi / 2)
    signs = np.array(cfg.signs)
    raw = pose * signs + true_off + np.array([0.05, -0.1, 0.02, 0.0, 0.3, -0.2])  # held roughly
    ticks = np.round(raw * 2048 / math.pi).astype(int)
    cfg = GelloConfig(**{**cfg.__dict__, "calibration_pose_rad": tuple(pose)})
    with DynamixelEmulator(dict(zip(cfg.ids, map(int, ticks), strict=True))) as emu, GelloLeader(cfg, emu.port) as leader:
        new_cfg, cal = calibrate_gello(leader, samples=2)
    np.testing.assert_allclose(new_cfg.offsets_rad, true_off, atol=1e-9)
    assert cal.residual_rad.max() < 0.31
    # brute force over multiples of pi/2 (GELLO's search) agrees with the closed form
    grid = np.arange(-16, 17) * math.pi / 2
    for j in range(6):
        best = grid[np.argmin([abs(signs[j] * (raw[j] - o) - pose[j]) for o in grid])]
        assert best == pytest.approx(calibrate_offsets(raw, pose, signs).offsets_rad[j])


def test_config_files_round_trip(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("DFMP_CONFIG_DIR", str(tmp_path))
    for robot, n in (("ur5", 6), ("panda", 7)):
        cfg = GelloConfig.load(robot)
        assert cfg.n_joints == n and cfg.gripper is not None
        saved = cfg.with_offsets(np.full(n, math.pi)).save()
        assert saved.parent == tmp_path / "gello"
        assert GelloConfig.load(robot).offsets_rad == (math.pi,) * n
    with pytest.raises(LeaderError, match="signs must be"):
        GelloConfig("x", (1,), (2,), (0,), (0,))
    with pytest.raises(LeaderError, match="unknown leader"):
        make_leader("no_such_leader")


def test_non_finite_config_is_refused_and_a_non_finite_reading_is_dropped_and_counted(monkeypatch) -> None:
    with pytest.raises(LeaderError, match="offsets_rad must be finite"):
        GelloConfig("x", (1,), (1,), (float("nan"),), (0,))
    cfg = _config(3, gripper=False)
    with DynamixelEmulator({1: 0, 2: 100, 3: 200}, baud=cfg.baud) as emu, GelloLeader(cfg, emu.port) as leader:
        with monkeypatch.context() as m:  # a mapping that yields NaN (e.g. a corrupt calibration)
            m.setattr(GelloConfig, "joints_rad", lambda self, ticks: np.full(len(ticks), np.nan))
            with pytest.raises(LeaderError, match=r"ticks \[0, 100, 200\].*not finite"):
                leader.read()
        assert leader.rejected == 1
        assert np.all(np.isfinite(leader.read().q))  # the next read goes on as normal


def test_emulator_errors_use_the_package_base() -> None:
    from dfmp.collect.errors import CollectError

    for bad in ({}, {254: 0}):
        with pytest.raises(CollectError, match="servo id"):
            DynamixelEmulator(bad)
    with pytest.raises(LeaderError, match="baud must be > 0, got 0"):
        DynamixelEmulator({1: 0}, baud=0)


def test_a_servo_that_vanishes_after_connect_is_named() -> None:
    cfg = _config(4, gripper=False)
    with DynamixelEmulator({i: 0 for i in cfg.ids}) as emu, GelloLeader(cfg, emu.port) as leader:
        leader.read()
        emu.unplug(3)
        with pytest.raises(LeaderError, match=r"sync read failed on .*no answer from Dynamixel id\(s\) \[3\]"):
            leader.read()
        assert leader.errors == 1


def test_a_calibrated_config_drops_the_uncalibrated_note(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("DFMP_CONFIG_DIR", str(tmp_path))
    cfg = GelloConfig.load("ur5")
    assert cfg.notes["status"].startswith("uncalibrated")
    ticks = np.round(np.array(cfg.calibration_pose_rad) * np.array(cfg.signs) * 2048 / math.pi).astype(int)
    servos = dict(zip(cfg.ids, map(int, ticks), strict=True)) | {cfg.gripper.id: cfg.gripper.open_ticks}
    with DynamixelEmulator(servos) as emu, GelloLeader(cfg, emu.port, baud=1_000_000) as leader:
        new_cfg, _ = calibrate_gello(leader, samples=1)
    saved = json.loads(Path(new_cfg.save()).read_text())
    assert "uncalibrated" not in json.dumps(saved["notes"]) and saved["notes"]["status"].startswith("calibrated")
    assert GelloConfig.load("ur5").notes == saved["notes"]
