"""The ruckig interpolator: limits on the sampled trajectory (finite differences), holds, clamping, inputs."""

from __future__ import annotations

import numpy as np
import pytest

from dfmp.robots.interpolator import InterpolatorError, JointInterpolator, gripper_max_step, slew_gripper
from dfmp.robots.spec import get_robot_spec


def _fd(qs: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = np.diff(qs, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    return v, a, j


@pytest.mark.parametrize("robot", ["ur5", "panda"])
def test_random_30hz_stream_stays_within_v_a_j_and_position_limits(robot: str) -> None:
    spec = get_robot_spec(robot)
    interp = JointInterpolator(spec)
    rng = np.random.default_rng(0)
    interp.reset(spec.q_home)
    per_target = int(round(spec.driver_hz / 30.0))
    lo, hi = spec.q_min, spec.q_max
    qs = [interp.state[0]]
    target = spec.q_home.copy()
    for _ in range(45):  # 1.5 s of a jumpy 30 Hz stream, some targets beyond the limits
        target = np.clip(target + rng.normal(0, 0.3, spec.n_joints), lo - 0.5, hi + 0.5)
        interp.set_target(target)
        for _ in range(per_target):
            qs.append(interp.update().q)
    qs = np.array(qs)
    v, a, j = _fd(qs, interp.dt_s)
    assert np.all(qs >= lo) and np.all(qs <= hi)
    assert np.all(np.abs(v) <= spec.v_max * (1 + 1e-6) + 1e-9), np.abs(v).max(0)
    assert np.all(np.abs(a) <= spec.a_max * (1 + 1e-4) + 1e-6), np.abs(a).max(0)
    assert np.all(np.abs(j) <= spec.j_max * (1 + 1e-3) + 1e-3), np.abs(j).max(0)
    assert np.abs(v).max() > 0.2  # it did move


def test_reaches_a_target_at_rest_and_reports_the_calculation() -> None:
    spec = get_robot_spec("ur5")
    interp = JointInterpolator(spec)
    interp.reset(spec.q_home)
    goal = spec.q_home + np.array([0.3, -0.2, 0.1, 0.0, 0.4, -0.5])
    interp.set_target(goal)
    first = interp.update()
    assert first.new_calculation and first.duration_us > 0
    assert not interp.update().new_calculation  # same input: no replanning
    for _ in range(3000):
        out = interp.update()
        if out.finished:
            break
    assert out.finished
    np.testing.assert_allclose(out.q, goal, atol=1e-9)
    np.testing.assert_allclose(out.qd, 0.0, atol=1e-9)


def test_target_beyond_limits_is_clamped_and_never_exceeded() -> None:
    spec = get_robot_spec("panda")
    interp = JointInterpolator(spec)
    interp.reset(spec.q_home)
    far = spec.q_max + 1.0
    np.testing.assert_array_equal(interp.set_target(far), spec.q_max)
    qs = np.array([interp.update().q for _ in range(3000)])
    assert np.all(qs <= spec.q_max)
    np.testing.assert_allclose(qs[-1], spec.q_max, atol=1e-9)


def test_hold_decelerates_within_limits_and_stays() -> None:
    spec = get_robot_spec("ur5")
    interp = JointInterpolator(spec)
    interp.reset(spec.q_home)
    interp.set_target(spec.q_home + 2.0)
    for _ in range(250):  # 0.5 s: at speed
        interp.update()
    v0 = np.abs(interp.state[1]).max()
    assert v0 > 1.0
    interp.hold()
    qs = [interp.state[0]]
    for _ in range(500):
        out = interp.update()
        qs.append(out.q)
    assert out.holding and out.finished
    np.testing.assert_allclose(out.qd, 0.0, atol=1e-9)
    qs = np.array(qs)
    v, a, _ = _fd(qs, interp.dt_s)
    assert np.all(np.abs(a) <= spec.a_max * (1 + 1e-4) + 1e-6)
    # stopping distance is bounded by v0 * (v0/a + a/j) (trapezoidal-acceleration stop)
    a_m, j_m = spec.a_max[0], spec.j_max[0]
    assert np.abs(qs[-1] - qs[0]).max() <= v0 * (v0 / a_m + a_m / j_m)
    np.testing.assert_allclose(qs[-50:], qs[-1:].repeat(50, 0), atol=1e-12)  # stays


def test_reset_starts_at_rest_holding_and_inputs_are_checked() -> None:
    spec = get_robot_spec("ur5")
    interp = JointInterpolator(spec)
    with pytest.raises(InterpolatorError, match="before reset"):
        interp.update()
    interp.reset(spec.q_home)
    out = interp.update()
    assert out.holding
    np.testing.assert_allclose(out.q, spec.q_home)
    with pytest.raises(InterpolatorError, match="expected 6"):
        interp.set_target(np.zeros(7))
    with pytest.raises(InterpolatorError, match="not finite"):
        interp.set_target(np.full(6, np.nan))
    with pytest.raises(InterpolatorError, match="dt_s"):
        JointInterpolator(spec, dt_s=0.0)
    with pytest.raises(InterpolatorError, match="limit_scale"):
        JointInterpolator(spec, limit_scale=1.5)


def test_gripper_slews_at_the_jaw_speed() -> None:
    spec = get_robot_spec("panda")
    step = gripper_max_step(spec, 0.002)
    # Franka Hand: 0.1 m/s over an 0.08 m stroke -> 1.25 strokes/s -> 0.0025 per 2 ms
    np.testing.assert_allclose(step, [0.1 / 0.08 * 0.002])
    g = np.zeros(1)
    for _ in range(100):
        g = slew_gripper(g, np.array([1.0]), step)
    np.testing.assert_allclose(g, [min(1.0, 100 * step[0])])
    assert slew_gripper(np.array([0.999]), np.array([2.0]), step)[0] == 1.0  # clipped into [0, 1]


@pytest.mark.parametrize("robot", ["ur5", "panda"])
def test_feedforward_stream_near_the_limits_keeps_v_a_j_and_positions(robot: str) -> None:
    """Targets with velocities, many at or beyond the limits, moving toward them: never a clamped stop."""
    spec = get_robot_spec(robot)
    interp = JointInterpolator(spec)
    rng = np.random.default_rng(3)
    interp.reset(spec.q_max - 0.05)
    every = int(round(spec.driver_hz / 30.0))
    qs = [interp.state[0]]
    for _ in range(45):
        target = spec.q_max - rng.uniform(-0.1, 0.3, spec.n_joints)  # some beyond q_max
        qd = rng.uniform(-1, 1, spec.n_joints) * spec.v_max  # often toward the limit
        interp.set_target(target, qd)
        for _ in range(every):
            qs.append(interp.update().q)
    for _ in range(500):  # the stream stops: coast, then hold
        qs.append(interp.update().q)
    qs = np.array(qs)
    v, a, j = _fd(qs, interp.dt_s)
    assert np.all(qs <= spec.q_max) and np.all(qs >= spec.q_min)
    assert np.all(np.abs(v) <= spec.v_max * (1 + 1e-6) + 1e-9)
    assert np.all(np.abs(a) <= spec.a_max * (1 + 1e-4) + 1e-6), np.abs(a).max(0)
    assert np.all(np.abs(j) <= spec.j_max * (1 + 1e-3) + 1e-3), np.abs(j).max(0)
    np.testing.assert_allclose(interp.state[1], 0.0, atol=1e-9)  # at rest


def test_a_moving_target_is_coasted_through_then_held() -> None:
    spec = get_robot_spec("panda")
    interp = JointInterpolator(spec, coast_s=0.05)
    interp.reset(spec.q_home)
    qd = np.full(7, 0.5)
    target = spec.q_home + 0.2
    interp.set_target(target, qd)
    outs = [interp.update() for _ in range(2000)]
    reached = next(i for i, o in enumerate(outs) if o.finished)
    np.testing.assert_allclose(outs[reached].q, target, atol=0.5 * interp.dt_s)  # sampled within one cycle of arrival
    np.testing.assert_allclose(outs[reached].qd, qd, atol=1e-6)  # passes the target at the stream's velocity
    held = next(i for i, o in enumerate(outs) if o.holding)
    assert (held - reached) * interp.dt_s == pytest.approx(0.05, abs=2 * interp.dt_s)
    end = outs[-1]
    assert end.holding and end.finished
    np.testing.assert_allclose(end.qd, 0.0, atol=1e-9)
    overshoot = end.q - target
    assert np.all(overshoot > 0) and np.all(overshoot <= qd * (0.05 + 2 * interp.dt_s) + interp.stopping_distance(qd))


def test_feedforward_toward_a_limit_is_dropped() -> None:
    spec = get_robot_spec("ur5")
    interp = JointInterpolator(spec)
    interp.reset(spec.q_home)
    at_limit = spec.q_home.copy()
    at_limit[2] = spec.q_max[2] - 0.01  # the elbow, 0.01 rad below +pi
    interp.set_target(at_limit, np.full(6, 1.0))
    tv = np.asarray(interp._inp.target_velocity)
    assert tv[2] == 0.0 and np.all(np.delete(tv, 2) == 1.0)


# A state ruckig 0.19.4 cannot plan from ("error in step 1, dof: 4"): a cup_stack rollout on the Panda pair,
# the target a few µrad away while the arm still accelerates.
_FAILING_STATE = {
    "q": [-0.1054793058039413, 0.1861939713460924, -0.1958947190294635, -2.317346040537051, 0.06017915243337941,
          2.499188638477373, 0.4391227835951753, 0.1143170537570228, 0.2030726565926127, 0.2040953392151251,
          -2.29334798834624, -0.06756269802357302, 2.491216254496395, 1.153528538389696],
    "qd": [-0.03469813167190416, 0.02651290754463095, 0.03121555155654704, 0.01510803499170941, -0.001113896649182712,
           0.01039280549833062, -0.002369785841744161, 0.03746669243620526, 0.02650244855609545, -0.03378597653381164,
           0.01593296887567603, 0.002421358104101544, 0.009819956808249874, 0.001573849733078225],
    "qdd": [-3.882629825736755, 1.941314912868354, 2.588419883824506, 3.235524854780589, 3.882629825736727,
            5.176839767648979, -5.176839767648924, 3.882629825736732, 1.941314912868354, -2.588419883824471,
            3.235524854780589, -3.882629825736687, 5.176839767648906, 5.176839767649006],
    "target": [-0.1054976153147248, 0.1862078700755023, -0.1958783280092679, -2.317337930312755, 0.06017892263092563,
               2.499194481124912, 0.4391210943363589, 0.1143367965073527, 0.2030865499075718, 0.2040776175271053,
               -2.293339451066889, -0.0675617913692738, 2.491221800589345, 1.153529815605143],
}


def test_a_plan_ruckig_cannot_compute_becomes_a_counted_hold_and_the_next_target_plans_again() -> None:
    import ruckig

    spec = get_robot_spec("panda_bimanual")
    it = JointInterpolator(spec)
    s = _FAILING_STATE
    it.reset(np.array(s["q"]))
    it._inp.current_velocity, it._inp.current_acceleration = s["qd"], s["qdd"]  # the kinematic state of the rollout
    it.set_target(np.array(s["target"]))
    raw = ruckig.Ruckig(spec.n_joints, it.dt_s)
    with pytest.raises(ruckig.RuckigError, match="error in step 1"):  # the library itself fails on this input
        raw.update(it._inp, ruckig.OutputParameter(spec.n_joints))
    out = it.update()  # ... the interpolator brakes instead of raising
    assert it.failed_plans == 1 and out.holding
    qd_prev = np.abs(np.array(s["qd"]))
    for _ in range(200):
        out = it.update()
        assert np.all(np.abs(out.qdd) <= spec.a_max + 1e-9)
    assert out.finished and np.abs(out.qd).max() < 1e-9 and qd_prev.max() > 0.03
    it.set_target(np.array(s["target"]))  # from rest the same target plans
    for _ in range(50):
        out = it.update()
    assert it.failed_plans == 1 and not out.holding
    np.testing.assert_allclose(out.q, s["target"], atol=1e-9)
