"""The safety layer: rejection, clamping, rate limit, watchdog, e-stop latch, the last-line sample check."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfmp.robots.safety import Command, SafetyConfig, SafetyError, SafetyLayer, SafetyStatus
from dfmp.robots.spec import get_robot_spec

MS = 1_000_000


@pytest.fixture
def layer() -> SafetyLayer:
    spec = get_robot_spec("ur5")
    s = SafetyLayer(spec, SafetyConfig(watchdog_timeout_s=0.1))
    s.reset(spec.q_home, np.zeros(1))
    return s


def cmd(q: np.ndarray, t_ns: int, g: float | None = 0.0) -> Command:
    return Command(np.asarray(q, float), np.zeros(0) if g is None else np.array([g]), t_ns)


def test_idle_until_the_first_command_then_tracks(layer: SafetyLayer) -> None:
    q0 = layer.spec.q_home
    out = layer.filter(0)
    assert out.status is SafetyStatus.IDLE and out.hold
    np.testing.assert_array_equal(out.q_target, q0)
    out = layer.filter(2 * MS, cmd(q0 + 0.001, 2 * MS))
    assert out.status is SafetyStatus.OK and out.new_target and not out.hold
    np.testing.assert_allclose(out.q_target, q0 + 0.001)
    out = layer.filter(4 * MS)
    assert out.status is SafetyStatus.OK and not out.new_target and not out.hold


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_commands_are_rejected_and_keep_the_previous_target(layer: SafetyLayer, bad: float) -> None:
    q0 = layer.spec.q_home
    layer.filter(0, cmd(q0, 0))
    q = q0.copy()
    q[3] = bad
    out = layer.filter(2 * MS, cmd(q, 2 * MS))
    assert out.status is SafetyStatus.REJECTED and "index [3]" in out.reason
    assert not out.new_target
    np.testing.assert_array_equal(out.q_target, q0)
    out = layer.filter(4 * MS, cmd(q0, 4 * MS, g=np.nan))
    assert out.status is SafetyStatus.REJECTED and "gripper" in out.reason
    assert layer.counters["rejected"] == 2


def test_wrong_lengths_are_rejected(layer: SafetyLayer) -> None:
    out = layer.filter(0, cmd(np.zeros(7), 0))
    assert out.status is SafetyStatus.REJECTED and "7 joint targets" in out.reason and out.hold
    out = layer.filter(0, Command(layer.spec.q_home, np.zeros(2), 0))
    assert out.status is SafetyStatus.REJECTED and "2 gripper" in out.reason


def test_out_of_limit_targets_are_clamped_and_the_rate_limited(layer: SafetyLayer) -> None:
    spec = layer.spec
    q0 = np.clip(spec.q_max - 0.01, None, spec.q_max)  # start next to the upper limits
    layer.reset(q0)
    out = layer.filter(0, cmd(spec.q_max + 1.0, 0, g=1.5))
    assert out.status is SafetyStatus.CLAMPED and "position limit" in out.reason and "gripper" in out.reason
    np.testing.assert_array_equal(out.q_target, spec.q_max)
    np.testing.assert_array_equal(out.gripper, [1.0])
    # a jump of 1 rad 33 ms after the last target: at most v_max * 33 ms
    out = layer.filter(33 * MS, cmd(spec.q_max - 1.0, 33 * MS))
    assert out.status is SafetyStatus.CLAMPED and "rate limit" in out.reason
    np.testing.assert_allclose(out.q_target, spec.q_max - spec.v_max * 0.033)
    assert layer.counters["clamped"] == 2


def test_watchdog_holds_on_a_stale_stream_and_resumes_on_a_fresh_command(layer: SafetyLayer) -> None:
    q0 = layer.spec.q_home
    layer.filter(0, cmd(q0, 0))
    assert layer.filter(100 * MS).status is SafetyStatus.OK  # exactly the timeout: still fresh
    out = layer.filter(102 * MS)
    assert out.status is SafetyStatus.STALE and out.hold and "102 ms" in out.reason
    layer.filter(104 * MS)
    assert layer.counters["stale"] == 1  # one event, not one per cycle
    # a rejected command does not refresh the watchdog
    assert layer.filter(106 * MS, cmd(np.full(6, np.nan), 106 * MS)).status is SafetyStatus.STALE
    out = layer.filter(108 * MS, cmd(q0 + 0.01, 108 * MS))
    assert out.status is SafetyStatus.OK and out.new_target and not out.hold


def test_estop_latches_until_cleared_and_needs_a_command_sent_after_the_clear(layer: SafetyLayer) -> None:
    q0 = layer.spec.q_home
    layer.filter(0, cmd(q0, 0))
    layer.estop("operator pressed the key")
    for t in (2, 4, 6):
        out = layer.filter(t * MS, cmd(q0 + 0.01, t * MS))
        assert out.status is SafetyStatus.ESTOP and out.hold and out.reason == "operator pressed the key"
    assert layer.estopped and layer.counters["ignored_estop"] == 3
    old = cmd(q0 + 0.02, 7 * MS)  # sent before the clear, delivered after it
    layer.clear_estop(8 * MS)
    out = layer.filter(9 * MS, old)
    assert out.hold and not out.new_target
    out = layer.filter(10 * MS, cmd(q0 + 0.02, 10 * MS))
    assert out.status is SafetyStatus.OK and out.new_target and not out.hold
    layer.reset(q0)
    layer.estop()
    layer.reset(q0)  # a reset does not clear the latch
    assert layer.filter(12 * MS).status is SafetyStatus.ESTOP


def test_limit_sample_clamps_position_and_step(layer: SafetyLayer) -> None:
    spec = layer.spec
    prev = spec.q_home
    ok = prev + spec.v_max * layer.dt_s * 0.5
    np.testing.assert_array_equal(layer.limit_sample(prev, ok), ok)
    assert layer.counters["sample_clamped"] == 0
    jump = layer.limit_sample(prev, prev + 1.0)
    np.testing.assert_allclose(jump - prev, spec.v_max * layer.dt_s, rtol=1e-5)
    edge = layer.limit_sample(spec.q_max, spec.q_max + 1e-3)
    assert np.all(edge <= spec.q_max)
    assert layer.counters["sample_clamped"] == 2


def test_config_is_validated() -> None:
    with pytest.raises(SafetyError, match="watchdog_timeout_s"):
        SafetyConfig(watchdog_timeout_s=0)
    with pytest.raises(SafetyError, match="rate_scale"):
        SafetyConfig(rate_scale=2.0)
    with pytest.raises(SafetyError, match="finite"):
        SafetyLayer(get_robot_spec("panda")).reset(np.full(7, np.nan))


_floats = st.floats(allow_nan=True, allow_infinity=True, width=64, min_value=None, max_value=None)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    stream=st.lists(
        st.tuples(st.lists(_floats, min_size=5, max_size=7), st.lists(_floats, max_size=2), st.integers(0, 60)),
        min_size=1,
        max_size=20,
    )
)
def test_any_command_stream_yields_finite_targets_inside_the_limits(stream) -> None:
    spec = get_robot_spec("ur5")
    layer = SafetyLayer(spec, SafetyConfig(watchdog_timeout_s=0.1))
    layer.reset(spec.q_home)
    t = 0
    prev, t_prev = layer.filter(t).q_target, None
    for q, g, gap_ms in stream:
        t += gap_ms * MS
        out = layer.filter(t, Command(np.array(q), np.array(g), t))
        assert np.all(np.isfinite(out.q_target)) and np.all(np.isfinite(out.gripper))
        assert np.all(out.q_target >= spec.q_min) and np.all(out.q_target <= spec.q_max)
        assert np.all((out.gripper >= 0) & (out.gripper <= 1))
        if out.new_target:
            if t_prev is not None:  # never faster than v_max since the last accepted target (one cycle at least)
                dt = max((t - t_prev) * 1e-9, layer.dt_s)
                assert np.all(np.abs(out.q_target - prev) <= spec.v_max * dt * (1 + 1e-9) + 1e-12)
            prev, t_prev = out.q_target, t


def test_stream_velocity_is_estimated_from_consecutive_targets(layer: SafetyLayer) -> None:
    q0 = layer.spec.q_home
    out = layer.filter(0, cmd(q0, 0))
    np.testing.assert_array_equal(out.qd_target, 0.0)  # one target: no velocity yet
    out = layer.filter(33 * MS, cmd(q0 + 0.033, 33 * MS))
    np.testing.assert_allclose(out.qd_target, 1.0)  # 0.033 rad in 33 ms
    out = layer.filter(35 * MS)
    np.testing.assert_allclose(out.qd_target, 1.0)  # kept between targets
    out = layer.filter(300 * MS, cmd(q0 + 0.04, 300 * MS))  # 267 ms gap > feedforward_gap_s
    np.testing.assert_array_equal(out.qd_target, 0.0)
    off = SafetyLayer(layer.spec, SafetyConfig(feedforward_gap_s=0.0))
    off.reset(q0)
    off.filter(0, cmd(q0, 0))
    np.testing.assert_array_equal(off.filter(33 * MS, cmd(q0 + 0.033, 33 * MS)).qd_target, 0.0)


def test_last_line_clamp_never_passes_nan():
    from dfmp.robots.safety import SafetyLayer
    from dfmp.robots.spec import get_robot_spec

    spec = get_robot_spec("ur5")
    layer = SafetyLayer(spec)
    q_prev = np.asarray(spec.q_home, float)
    bad = q_prev.copy()
    bad[2] = np.nan
    out = layer.limit_sample(q_prev, bad)
    assert np.all(np.isfinite(out)) and np.array_equal(out, q_prev)


def test_nan_gripper_reading_is_not_held():
    from dfmp.robots.safety import SafetyLayer
    from dfmp.robots.spec import get_robot_spec

    spec = get_robot_spec("ur5")
    layer = SafetyLayer(spec)
    layer.reset(spec.q_home, np.array([np.nan]))
    out = layer.filter(0, None)
    assert np.all(np.isfinite(out.gripper))
