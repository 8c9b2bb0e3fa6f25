"""Controller: joint and EE (mink IK) actions become commands; holds on timeout/stale; NaN never reaches a command."""

from __future__ import annotations

import numpy as np
import pytest

from dfmp.clock import SimClock
from dfmp.deploy.controller import Controller, ControllerConfig, ControlStatus
from dfmp.deploy.errors import DeployError
from dfmp.messages import ActionChunk, ActionSpace, JointState
from dfmp.rate import RateLoop
from dfmp.robots.spec import get_robot_spec

DT = 33_333_333
SPEC = get_robot_spec("ur5")


def state(q=None, t=0) -> JointState:
    q = SPEC.q_home if q is None else q
    n = SPEC.n_joints
    return JointState(t, SPEC.joint_names, q, np.zeros(n), np.zeros(n), np.zeros(1))


def joint_chunk(stamp_ns: int, seq: int, offset: float = 0.0, T: int = 16) -> ActionChunk:
    q = SPEC.q_home + offset + 0.01 * np.arange(T)[:, None]
    g = np.full((T, 1), 0.5)
    return ActionChunk(stamp_ns, DT, np.hstack([q, g]), ActionSpace.JOINT, start_offset=-1, seq=seq)


def test_joint_action_becomes_command_and_reports_latency():
    ctrl = Controller(SPEC)
    assert ctrl.step(0, state()).status is ControlStatus.WAITING
    assert ctrl.step(0, state()).command is None
    c = joint_chunk(0, seq=7)
    assert ctrl.on_chunk(c, arrival_ns=60_000_000)
    out = ctrl.step(2 * DT, state(t=2 * DT))
    assert out.status is ControlStatus.OK and out.new_chunk and out.chunk_seq == 7
    assert out.latency_ns == 2 * DT
    np.testing.assert_allclose(out.command.position, c.actions[3, :6], atol=1e-6)
    np.testing.assert_allclose(out.command.gripper, [0.5])
    assert out.command.source == "controller"
    assert not ctrl.step(3 * DT, state()).new_chunk


def test_holds_last_target_on_timeout_and_on_stale_plan():
    ctrl = Controller(SPEC, ControllerConfig(chunk_timeout_s=0.2))
    ctrl.on_chunk(joint_chunk(0, 0), arrival_ns=0)
    ok = ctrl.step(5 * DT, state())
    held = ctrl.step(7 * DT, state())  # 233 ms since the last chunk > 200 ms
    assert held.status is ControlStatus.HOLD_TIMEOUT and held.status.holding
    assert "no fresh chunk" in held.reason
    np.testing.assert_array_equal(held.command.position, ok.command.position)
    # a long timeout: the plan itself runs out first
    ctrl2 = Controller(SPEC, ControllerConfig(chunk_timeout_s=5.0))
    ctrl2.on_chunk(joint_chunk(0, 0), arrival_ns=0)
    last = ctrl2.step(14 * DT, state())
    stale = ctrl2.step(16 * DT, state())
    assert stale.status is ControlStatus.HOLD_STALE
    np.testing.assert_array_equal(stale.command.position, last.command.position)
    assert np.all(np.isfinite(stale.command.position))


def test_nan_chunk_never_reaches_a_command():
    ctrl = Controller(SPEC)
    ctrl.on_chunk(joint_chunk(0, 0), arrival_ns=0)
    good = ctrl.step(DT, state())
    bad = joint_chunk(2 * DT, 1).actions.copy()
    bad[:, 2] = np.nan
    assert not ctrl.on_chunk(ActionChunk(2 * DT, DT, bad, start_offset=-1, seq=1), arrival_ns=2 * DT)
    assert ctrl.counters["chunks_refused"] == 1 and ctrl.scheduler.counters["nonfinite"] == 1
    out = ctrl.step(3 * DT, state())
    assert out.chunk_seq == 0 and np.all(np.isfinite(out.command.position))
    assert not np.allclose(out.command.position, good.command.position)


def test_wrong_action_space_or_dimension_is_refused():
    ctrl = Controller(SPEC)
    ee = ActionChunk(0, DT, np.zeros((16, 8)), ActionSpace.EE)
    assert not ctrl.on_chunk(ee, 0)
    assert not ctrl.on_chunk(ActionChunk(0, DT, np.zeros((16, 9))), 0)
    assert ctrl.step(0, state()).status is ControlStatus.WAITING
    with pytest.raises(DeployError, match="hz"):
        ControllerConfig(hz=0)


def test_ee_actions_go_through_ik():
    from dfmp.robots.kinematics import Kinematics

    kin = Kinematics(SPEC)
    rng = np.random.default_rng(3)
    q_goal = SPEC.q_home + rng.uniform(-0.2, 0.2, SPEC.n_joints)
    pose = kin.fk(q_goal)[0]
    acts = np.tile(np.concatenate([pose, [1.0]]), (16, 1))
    acts[:, 3:7] *= 2.0  # an un-normalized quaternion is normalized before IK
    ctrl = Controller(SPEC, ControllerConfig(action_space=ActionSpace.EE))
    ctrl.on_chunk(ActionChunk(0, DT, acts, ActionSpace.EE, start_offset=-1), 0)
    out = None
    for k in range(4):  # IK is seeded by the last target, so it converges over a few cycles at most
        out = ctrl.step(k * DT, state(q_goal + 0.05))
    assert out.status is ControlStatus.OK
    reached = kin.fk(out.command.position)[0]
    assert np.linalg.norm(reached[:3] - pose[:3]) < 1e-3
    assert np.all(out.command.position >= SPEC.q_min) and np.all(out.command.position <= SPEC.q_max)
    np.testing.assert_allclose(out.command.gripper, [1.0])


def test_bimanual_ee_actions_are_8_per_arm_and_solved_per_arm():
    from dfmp.robots.kinematics import Kinematics

    spec = get_robot_spec("panda_bimanual")
    kin = Kinematics(spec)
    rng = np.random.default_rng(4)
    q_goal = spec.q_home + rng.uniform(-0.2, 0.2, spec.n_joints)
    poses = kin.fk(q_goal)  # (2, 7) in the robot frame, one per arm
    grips = [0.2, 0.9]
    acts = np.tile(np.concatenate([poses[0], [grips[0]], poses[1], [grips[1]]]), (16, 1))  # (16, 16): [pose, g] per arm
    ctrl = Controller(spec, ControllerConfig(action_space=ActionSpace.EE))
    ctrl.on_chunk(ActionChunk(0, DT, acts, ActionSpace.EE, start_offset=-1), 0)
    n = spec.n_joints
    out = None
    for k in range(4):
        out = ctrl.step(k * DT, JointState(k * DT, spec.joint_names, q_goal + 0.05, np.zeros(n), np.zeros(n), np.zeros(2)))
    assert out.status is ControlStatus.OK
    reached = kin.fk(out.command.position)
    np.testing.assert_allclose(reached[:, :3], poses[:, :3], atol=1e-3)  # each arm at its own target
    np.testing.assert_allclose(out.command.gripper, grips)


def test_prepare_builds_the_ee_ik_before_the_first_cycle_and_joint_control_needs_none():
    from dfmp.robots.kinematics import Kinematics

    spec = get_robot_spec("panda_bimanual")
    ctrl = Controller(spec, ControllerConfig(action_space=ActionSpace.EE))
    assert ctrl._ik is None
    ctrl.prepare()
    ik = ctrl._ik
    assert ik is not None
    pose = Kinematics(spec).fk(spec.q_home)
    acts = np.tile(np.concatenate([pose[0], [0.0], pose[1], [0.0]]), (16, 1))
    ctrl.on_chunk(ActionChunk(0, DT, acts, ActionSpace.EE, start_offset=-1), 0)
    n = spec.n_joints
    out = ctrl.step(0, JointState(0, spec.joint_names, spec.q_home, np.zeros(n), np.zeros(n), np.zeros(2)))
    assert out.status is ControlStatus.OK and ctrl._ik is ik  # the cycle used the prepared solver, built none
    joint = Controller(SPEC)
    joint.prepare()
    assert joint._ik is None


def test_counts_overruns_from_the_rate_loop():
    clock = SimClock()
    loop = RateLoop(30.0, clock)
    ctrl = Controller(SPEC)
    ctrl.on_chunk(joint_chunk(0, 0), 0)
    loop.sleep()
    for k in range(5):
        if k == 2:
            clock.advance_ns(50_000_000)  # a cycle that took 50 ms of a 33 ms period
        out = ctrl.step(clock.now_ns(), state(), loop.sleep())
        assert out.overrun == (k == 2)
    assert ctrl.counters["overruns"] == 1 and loop.stats().overruns == 1
