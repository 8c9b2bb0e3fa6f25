"""Arm–arm / arm–table clearance (coal on capsules fitted to the URDF meshes) and the safety layer's use of it."""

from __future__ import annotations

import numpy as np
import pytest

from dfmp.robots.collision import CollisionChecker, bounding_capsule, fit_capsules
from dfmp.robots.safety import Command, SafetyConfig, SafetyLayer, SafetyStatus
from dfmp.robots.spec import get_robot_spec

MS = 1_000_000


@pytest.fixture(scope="module")
def spec():
    return get_robot_spec("panda_bimanual")


@pytest.fixture(scope="module")
def checker(spec) -> CollisionChecker:
    return CollisionChecker(spec)


def crossing(spec, q1_left: float) -> np.ndarray:
    """Both Pandas at home, the left shoulder upright (0), elbow opened to -2.0 rad, base turned to ``q1_left``: from 0 to
    -2.8 rad the left arm sweeps through the right arm (clear at both ends, in contact in between)."""
    q = spec.q_home.copy()
    q[1], q[3], q[0] = 0.0, -2.0, q1_left
    return q


def test_bounding_capsule_holds_every_point() -> None:
    rng = np.random.default_rng(0)
    for scale in ([0.3, 0.05, 0.05], [0.1, 0.1, 0.1], [0.02, 0.2, 0.01]):
        pts = rng.normal(size=(200, 3)) * scale + rng.normal(size=3)
        a, b, r = bounding_capsule(pts)
        ab = b - a
        t = np.clip((pts - a) @ ab / max(ab @ ab, 1e-18), 0.0, 1.0)
        d = np.linalg.norm(pts - (a + t[:, None] * ab), axis=1)
        assert d.max() <= r + 1e-9
        assert d.max() >= r - 1e-9  # tight: some point is on the surface


def test_an_l_shaped_link_gets_two_capsules_that_hold_it() -> None:
    rng = np.random.default_rng(2)
    a1, a2 = rng.uniform(0, 2 * np.pi, 300), rng.uniform(0, 2 * np.pi, 100)
    tube = np.c_[0.03 * np.cos(a1), 0.03 * np.sin(a1), rng.uniform(0, 0.3, 300)]  # 3 cm tube along z, 30 cm long
    housing = np.c_[rng.uniform(0, 0.12, 100), 0.03 * np.cos(a2), 0.03 * np.sin(a2)]  # and a 12 cm one along x at its foot
    pts = np.concatenate([tube, housing])
    caps = fit_capsules(pts)
    assert len(caps) == 2
    d = np.full(len(pts), np.inf)
    for a, b, r in caps:
        ab = b - a
        t = np.clip((pts - a) @ ab / max(ab @ ab, 1e-18), 0.0, 1.0)
        d = np.minimum(d, np.linalg.norm(pts - (a + t[:, None] * ab), axis=1) - r)
    assert d.max() <= 1e-9
    assert max(r for _, _, r in caps) < bounding_capsule(pts)[2]


def test_capsules_are_never_farther_than_the_meshes(spec, checker) -> None:
    mesh = CollisionChecker(spec, geometry="mesh", table_z_m=None)
    caps = CollisionChecker(spec, table_z_m=None)
    rng = np.random.default_rng(1)
    for _ in range(4):
        q = crossing(spec, rng.uniform(-2.8, 0.0)) + rng.normal(0, 0.2, spec.n_joints)
        q = np.clip(q, spec.q_min, spec.q_max)
        assert caps.clearance(q).distance_m <= mesh.clearance(q).distance_m + 1e-9


def test_clearance_names_the_tightest_pair_and_the_table(spec, checker) -> None:
    home = checker.clearance(spec.q_home)
    assert home.ok and home.slack_m == pytest.approx(home.distance_m - 0.03)
    inside = checker.clearance(crossing(spec, -1.4))
    assert not inside.ok and inside.what.startswith("left/") and "right/" in inside.what
    low = spec.q_home.copy()
    low[1], low[3] = 1.3, -2.0  # the left arm leans forward and folds down: its wrist into the table
    c = checker.clearance(low)
    assert c.what.endswith("– table") and c.what.startswith("left/") and not c.ok
    assert c.margin_m == pytest.approx(0.01)


def test_sweep_stops_before_the_other_arm(spec, checker) -> None:
    q0, q1 = crossing(spec, 0.0), crossing(spec, -2.8)
    assert checker.clearance(q0).ok and checker.clearance(q1).ok  # both ends are clear: only the move is not
    q_ok, hit = checker.sweep(q0, q1, 0.05)
    assert hit is not None and not hit.ok
    assert checker.clearance(q_ok).ok and -2.8 < q_ok[0] < 0.0
    q_back, hit_back = checker.sweep(q_ok, q0, 0.05)  # moving away is clear
    assert hit_back is None and np.array_equal(q_back, q0)


def test_safety_layer_clamps_then_refuses_a_target_through_the_other_arm(spec) -> None:
    layer = SafetyLayer(spec, SafetyConfig(watchdog_timeout_s=1.0))
    assert layer.collision is not None  # on by default for a robot with two arms
    layer.reset(crossing(spec, 0.0), np.zeros(2))
    target = crossing(spec, -2.8)
    out = layer.filter(0, Command(target, np.zeros(2), 0))
    assert out.status is SafetyStatus.CLAMPED and "collision: left/" in out.reason
    assert layer.collision.clearance(out.q_target).ok and out.q_target[0] > -2.8
    # sent again and again: each time it creeps closer (by less than one sweep step), until not one step is clear
    t = 0
    for _ in range(10):
        t += 1000 * MS
        out = layer.filter(t, Command(target, np.ones(2), t))
        if out.status is SafetyStatus.REJECTED:
            break
        assert out.status is SafetyStatus.CLAMPED and layer.collision.clearance(out.q_target).ok
    assert out.status is SafetyStatus.REJECTED and "collision" in out.reason
    held = out.q_target.copy()
    assert held[0] > -2.8 and layer.collision.clearance(held).slack_m < 0.01  # stopped at the margin, not past the arm
    assert layer.counters["collision"] >= 2 and layer.counters["rejected"] == 1
    # the left arm keeps pushing while the right arm moves: the left one is held, the right one follows
    both = target.copy()
    both[7] = spec.q_home[7] - 0.05  # the right arm turns away
    out = layer.filter(t + 4 * MS, Command(both, np.zeros(2), t + 4 * MS))
    assert out.status is SafetyStatus.CLAMPED and "left held" in out.reason
    np.testing.assert_array_equal(out.q_target[:7], held[:7])
    assert both[7] <= out.q_target[7] < spec.q_home[7]  # toward its target (as far as the rate limit lets it)


def test_single_arm_has_no_clearance_check_unless_asked() -> None:
    ur5 = get_robot_spec("ur5")
    assert SafetyLayer(ur5).collision is None
    layer = SafetyLayer(ur5, SafetyConfig(collision=True))
    assert layer.collision is not None and layer.collision.n_arm_pairs == 0 and layer.collision.n_pairs > 0
