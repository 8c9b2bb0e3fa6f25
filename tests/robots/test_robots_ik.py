"""mink IK: reaches reachable targets within 1 mm, never leaves the limits, refuses NaN, survives unreachable."""

from __future__ import annotations

import numpy as np
import pytest

from dfmp.robots.errors import IKError
from dfmp.robots.ik import IKSolver
from dfmp.robots.kinematics import Kinematics
from dfmp.robots.spec import get_robot_spec


@pytest.fixture(scope="module", params=["ur5", "panda"])
def setup(request):
    spec = get_robot_spec(request.param)
    return spec, Kinematics(spec), IKSolver(spec)


def _inside(spec, q):
    return np.all(q >= spec.q_min - 1e-12) and np.all(q <= spec.q_max + 1e-12)


def test_reaches_random_reachable_targets_within_1mm(setup):
    spec, kin, ik = setup
    rng = np.random.default_rng(0)
    for _ in range(30):
        q_goal = np.clip(spec.q_home + rng.uniform(-0.6, 0.6, spec.n_joints), spec.q_min, spec.q_max)
        q_start = np.clip(q_goal + rng.uniform(-0.3, 0.3, spec.n_joints), spec.q_min, spec.q_max)
        target = kin.fk(q_goal)
        res = ik.solve_full(q_start, target)
        assert res.converged, (res.pos_err_m, res.rot_err_rad)
        assert _inside(spec, res.q)
        reached = kin.fk(res.q)[0]
        assert np.linalg.norm(reached[:3] - target[0, :3]) < 1e-3
        assert min(np.abs(reached[3:] - target[0, 3:]).max(), np.abs(reached[3:] + target[0, 3:]).max()) < 2e-3


def test_accepts_homogeneous_transforms(setup):
    spec, kin, ik = setup
    q_goal = np.clip(spec.q_home + 0.2, spec.q_min, spec.q_max)
    q = ik.solve(spec.q_home, kin.fk_matrices(q_goal)[0])
    np.testing.assert_allclose(kin.fk(q)[0, :3], kin.fk(q_goal)[0, :3], atol=1e-3)


def test_unreachable_target_stays_inside_limits(setup):
    spec, kin, ik = setup
    target = kin.fk(spec.q_home)[0]
    target[:3] = [3.0, 0.0, 0.5]  # 3 m away: beyond either arm's reach
    res = ik.solve_full(spec.q_home, target)
    assert not res.converged
    assert _inside(spec, res.q)
    assert np.all(np.isfinite(res.q))
    # The answer moved the TCP toward the target.
    assert np.linalg.norm(kin.fk(res.q)[0, :3] - target[:3]) < np.linalg.norm(kin.fk(spec.q_home)[0, :3] - target[:3])


def test_current_configuration_outside_limits_is_brought_inside(setup):
    spec, kin, ik = setup
    q_bad = spec.q_max + 0.5
    q = ik.solve(q_bad, kin.fk(spec.q_home))
    assert _inside(spec, q)


def test_nan_and_bad_shapes_are_refused(setup):
    spec, kin, ik = setup
    target = kin.fk(spec.q_home)
    bad = target.copy()
    bad[0, 0] = np.nan
    with pytest.raises(IKError, match="finite"):
        ik.solve(spec.q_home, bad)
    q_nan = spec.q_home.copy()
    q_nan[0] = np.inf
    with pytest.raises(IKError, match="finite"):
        ik.solve(q_nan, target)
    with pytest.raises(IKError, match="shape"):
        ik.solve(spec.q_home, np.zeros(6))
    zero_quat = target.copy()
    zero_quat[0, 3:] = 0
    with pytest.raises(IKError, match="quaternion"):
        ik.solve(spec.q_home, zero_quat)


def test_bimanual_solves_each_arm():
    spec = get_robot_spec("panda_bimanual")
    kin, ik = Kinematics(spec), IKSolver(spec)
    rng = np.random.default_rng(3)
    q_goal = np.clip(spec.q_home + rng.uniform(-0.4, 0.4, spec.n_joints), spec.q_min, spec.q_max)
    res = ik.solve_full(spec.q_home, kin.fk(q_goal))
    assert res.converged and res.pos_err_m.shape == (2,)
    np.testing.assert_allclose(kin.fk(res.q)[:, :3], kin.fk(q_goal)[:, :3], atol=1e-3)
