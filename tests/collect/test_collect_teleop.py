"""Teleop bridge: refuses a misaligned start (naming joints), ramps rate-limited, then follows."""

from __future__ import annotations

import numpy as np
import pytest

from dfmp.collect.errors import AlignmentError, LeaderError
from dfmp.collect.leaders.base import LeaderReading
from dfmp.collect.teleop import TeleopBridge, TeleopConfig, TeleopPhase

DT = 10_000_000  # 100 Hz leader


def test_refuses_misaligned_start_and_names_the_joints() -> None:
    bridge = TeleopBridge(TeleopConfig(max_start_gap_rad=0.8), joint_names=[f"j{i}" for i in range(6)])
    follower = np.zeros(6)
    leader = np.array([0.0, 0.9, 0.1, -1.5, 0.0, 0.8])
    out = bridge.step(LeaderReading(0, leader, [0.0]), follower)
    assert out.phase is TeleopPhase.REFUSED and out.command is None
    assert [g.name for g in out.gaps] == ["j3", "j1"]  # worst first; 0.8 exactly is allowed
    assert "j3 -1.500 rad" in out.message and "j1 +0.900 rad" in out.message
    # NaN on the follower is never "aligned"
    assert bridge.step(LeaderReading(1, np.zeros(6), [0.0]), np.full(6, np.nan)).phase is TeleopPhase.REFUSED


def test_ramps_at_the_speed_limit_then_follows() -> None:
    cfg = TeleopConfig(max_start_gap_rad=0.8, ramp_speed_rad_s=0.5, done_tol_rad=1e-3)
    bridge = TeleopBridge(cfg)
    follower = np.zeros(3)
    leader = np.array([0.5, -0.2, 0.0])
    prev = follower.copy()
    phases, t = [], 0
    for k in range(200):
        t = k * DT
        out = bridge.step(LeaderReading(t, leader, [0.3]), follower)
        phases.append(out.phase)
        step = out.command.position - prev
        assert np.all(np.abs(step) <= 0.5 * DT / 1e9 + 1e-12)
        prev = out.command.position
        if out.phase is TeleopPhase.FOLLOWING:
            break
    # 0.5 rad at 0.5 rad/s: about 1 s of ramp = ~100 steps of 10 ms
    assert 95 <= len(phases) <= 105
    assert phases[0] is TeleopPhase.RAMPING and phases[-1] is TeleopPhase.FOLLOWING
    out = bridge.step(LeaderReading(t + DT, leader + 0.3, [1.0]), follower)
    np.testing.assert_array_equal(out.command.position, leader + 0.3)  # following: no rate limit
    assert out.command.source == "teleop" and out.command.gripper[0] == 1.0
    bridge.reset()
    assert bridge.step(LeaderReading(0, leader + 2.0, [0.0]), follower).phase is TeleopPhase.REFUSED


def test_config_validation() -> None:
    with pytest.raises(AlignmentError, match="max_start_gap_rad"):
        TeleopConfig(max_start_gap_rad=-1)
    with pytest.raises(AlignmentError, match="joints"):
        TeleopBridge().step(LeaderReading(0, np.zeros(3), []), np.zeros(4))


def test_non_finite_leader_readings_are_refused_with_the_entries_named() -> None:
    with pytest.raises(LeaderError, match=r"q\[1\]=nan"):
        LeaderReading(0, [0.0, np.nan, 0.0], [0.0])
    with pytest.raises(LeaderError, match=r"gripper\[0\]=inf"):
        LeaderReading(0, np.zeros(3), [np.inf])


def test_one_nan_leader_sample_neither_poisons_the_ramp_nor_stops_following() -> None:
    """Regression: a NaN sample used to enter the ramp state, and the bridge stayed in RAMPING forever."""
    bridge = TeleopBridge(TeleopConfig(ramp_speed_rad_s=0.5, done_tol_rad=1e-3))
    follower, leader = np.zeros(3), np.array([0.2, 0.0, -0.1])
    assert bridge.step_sample(0, leader, [0.0], follower).phase is TeleopPhase.RAMPING
    assert bridge.step_sample(DT, np.array([np.nan, 0.0, 0.0]), [0.0], follower) is None
    assert bridge.step_sample(DT, leader, [np.nan], follower) is None
    assert bridge.rejected == 2 and bridge.phase is TeleopPhase.RAMPING
    phases = []
    for k in range(2, 100):
        out = bridge.step_sample(k * DT, leader, [0.0], follower)
        assert np.all(np.isfinite(out.command.position))
        phases.append(out.phase)
        if out.phase is TeleopPhase.FOLLOWING:
            break
    assert phases[-1] is TeleopPhase.FOLLOWING
    assert bridge.step_sample(k * DT, np.full(3, np.inf), [0.0], follower) is None  # while following too
    out = bridge.step_sample((k + 1) * DT, leader + 0.01, [1.0], follower)
    assert out.phase is TeleopPhase.FOLLOWING and bridge.rejected == 3
    np.testing.assert_array_equal(out.command.position, leader + 0.01)
