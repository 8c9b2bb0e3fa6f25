"""cup_stack (two arms): the scene for both bimanual robots, the nesting check, the per-arm expert and action layout."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dfmp.sim.errors import SimError
from dfmp.sim.expert import Waypoint, WaypointExpert, WaypointPath
from dfmp.sim.rollout import rollout
from dfmp.sim.tasks import make_task
from dfmp.sim.tasks.cup_stack import CUP_HEIGHT_M, GRASP_DEPTH_M, MEET_XY_M, WAIT_OFFSET_M


@pytest.fixture(scope="module")
def panda_task():
    return make_task("cup_stack", robot="panda_bimanual")


@pytest.mark.parametrize("robot", ["panda_bimanual", "ur5_bimanual"])
def test_scene_builds_with_both_arms_and_two_cups(robot):
    task = make_task("cup_stack", robot=robot)
    m = task.world.model
    spec = task.robot
    # every arm joint and finger of both arms is actuated, under its arm's prefix
    for arm in spec.arms:
        for j in (*arm.joint_names, "finger_left", "finger_right"):
            assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, arm.prefix + j) >= 0, arm.prefix + j
    obs = task.reset(0)
    assert obs["state"].shape == (spec.n_joints + 2 + 14,) == (task.obs_dim,)
    left, right = task.cup_pose(0), task.cup_pose(1)
    assert left[1] > 0.1 and right[1] < -0.1  # each cup starts on its arm's side
    # both arms at home: their TCPs differ by exactly the mounts' offset (0.6 m along y)
    np.testing.assert_allclose(task.tcp_xyz(0) - task.tcp_xyz(1), spec.arms[0].mount_xyz - spec.arms[1].mount_xyz, atol=1e-9)
    # the scene puts each arm where pin's kinematics (mount transform included) says, at random joints
    from dfmp.robots.kinematics import Kinematics

    kin, rng = Kinematics(spec), np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(np.maximum(spec.q_min, -np.pi), np.minimum(spec.q_max, np.pi))
        task.world.reset(q=q)
        np.testing.assert_allclose(task.world.ee_pose()[:, :3], kin.fk(q)[:, :3], atol=1e-6)


def _place(task, k, xyz):
    a = task._cup_qadr[k]
    task.world.data.qpos[a : a + 7] = [*xyz, 1, 0, 0, 0]
    task.world.data.qvel[:] = 0


def _settle(task, n=150):
    q, g = task.world.q(), np.zeros(2)
    for _ in range(n):
        task.world.set_targets(q, g)
        task.world.step()


def test_success_needs_one_cup_nested_in_the_other(panda_task):
    task = panda_task
    task.reset(0)
    mx, my = MEET_XY_M
    # side by side on the table: upright, released, not stacked
    _place(task, 0, (mx, my + 0.05, 0.0))
    _place(task, 1, (mx, my - 0.05, 0.0))
    _settle(task)
    assert task.upper_cup() is None and not task.success()
    # the right cup dropped into the left one: nested, the right cup on top
    _place(task, 0, (mx, my, 0.0))
    _place(task, 1, (mx, my, 0.045))
    _settle(task)
    assert task.upper_cup() == 1 and task.success()
    assert 0.02 < task.cup_pose(1)[2] < 0.05
    # stood on the other cup's rim (off-centre by more than a rim radius): not nested
    _place(task, 1, (mx + 0.04, my, CUP_HEIGHT_M + 0.002))
    mujoco.mj_forward(task.world.model, task.world.data)
    assert task.upper_cup() is None and not task.success()


def test_holding_still_fails(panda_task):
    class Hold:
        def act(self, obs, t_s):
            return obs["state"][:14], np.zeros(2)

    res = rollout(panda_task, Hold(), seed=1, max_steps=30)
    assert not res.success and res.mode is None and res.stage is None


def test_stacked_cups_still_gripped_is_not_success(panda_task):
    """The expert's plan with the top arm never opening its hand: nested, but not released."""
    task = panda_task
    task.reset(2)
    full = task.expert(np.random.default_rng([2, 1]))
    top = task.modes.index(full.mode)
    holding = []
    for k, path in enumerate(full.paths):
        pts = path._points
        if k == top:
            pts = [Waypoint(w.xyz, w.yaw_rad, 1.0 if i > 3 else w.gripper, w.duration_s) for i, w in enumerate(pts)]
            x, y, _ = pts[-4].xyz  # lowered into the other cup, then on down to the nested height, still closed
            pts = [*pts[:-3], Waypoint((x, y, 0.038 + CUP_HEIGHT_M - GRASP_DEPTH_M), pts[-4].yaw_rad, 1.0, 0.6)]
        holding.append(WaypointPath(pts[0], pts[1:]))
    expert = WaypointExpert.from_paths(task.ik, task.world.q(), holding, full.mode)
    res = rollout(task, lambda rng: expert, seed=2, max_steps=320)
    assert res.mode == full.mode and not res.success
    assert res.stage == "nested"  # every stage reached, only the release is missing


def test_expert_action_layout_is_per_arm(panda_task):
    res = rollout(panda_task, panda_task.expert, seed=0, max_steps=100, record=True)
    spec = panda_task.robot
    assert res.actions.shape == (100, 16)
    q, g = spec.split_action(res.actions)
    # columns 7 and 15 are the left and right grippers: both close on their cups from 2.5 s to 3.0 s
    np.testing.assert_array_equal(res.actions[:, [7, 15]], g)
    assert g[0].tolist() == [0.0, 0.0] and np.all(g[-1] == 1.0)
    np.testing.assert_allclose(q[:, :7], res.actions[:, :7])


def test_from_paths_needs_one_path_per_arm(panda_task):
    w = Waypoint((0.4, 0.2, 0.2), 0.0, 0.0, 1.0)
    with pytest.raises(SimError, match="2 arms, got 1 waypoint paths"):
        WaypointExpert.from_paths(panda_task.ik, panda_task.world.q(), [WaypointPath(w, [w])], "x")
    with pytest.raises(SimError, match="from_paths"):
        WaypointExpert(panda_task.ik, panda_task.world.q(), w, [w], "x")


def test_cli_expert_json_bimanual():
    import json

    from typer.testing import CliRunner

    from dfmp.cli import build_app

    res = CliRunner().invoke(build_app(), ["sim", "expert", "--task", "cup_stack", "--robot", "panda_bimanual",
                                           "--episodes", "2", "--seed", "1", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output.strip().splitlines()[-1])
    assert out["episodes"] == 2 and out["success_rate"] == 1.0
    assert set(out["mode_fractions"]) <= {"left_on_top", "right_on_top"} and sum(out["mode_fractions"].values()) == 1.0
    bad = CliRunner().invoke(build_app(), ["sim", "expert", "--task", "cup_stack", "--robot", "panda", "--episodes", "1"])
    assert bad.exit_code != 0 and "2-arm" in bad.output


@pytest.mark.parametrize("robot", ["panda_bimanual", "ur5_bimanual"])
def test_the_expert_keeps_the_hands_clear_of_the_safety_margin(robot):
    """Every target of the expert passes the safety layer's arm-arm check (robots/collision.py) with its default
    margin: an expert that brushes the other hand is clamped there and fails live and lock-step collect."""
    from dfmp.robots.collision import CollisionChecker
    from dfmp.robots.safety import SafetyConfig

    task = make_task("cup_stack", robot)
    cfg = SafetyConfig()
    checker = CollisionChecker(task.robot, cfg.arm_margin_m, cfg.table_z_m, cfg.table_margin_m)
    res = rollout(task, task.expert, seed=0, record=True)
    assert res.success
    q_all, _ = task.robot.split_action(res.actions)  # (T, n_total) [rad]
    tight = min(checker.clearance(q).slack_m for q in q_all)
    assert tight >= 0.0, f"the expert comes {-tight * 1e3:.0f} mm inside the {cfg.arm_margin_m * 1e3:.0f} mm margin"


class _NudgeBottomCup:
    """The expert, with the bottom cup pushed 2 cm along +x after it was set down (before the top arm looks)."""

    def __init__(self, task, seed: int, blind: bool) -> None:
        task.reset(seed)  # the expert plans from the episode's cups (rollout resets to the same seed)
        self.task, self.expert = task, task.expert(np.random.default_rng([seed, 1]))
        self.t_nudge = self.expert.replan.at_s - 0.2
        self.bottom = 1 - task.modes.index(self.expert.mode)
        if blind:
            self.expert.replan = None
        self.nudged = False

    def act(self, obs, t_s):
        if not self.nudged and t_s >= self.t_nudge:
            a = self.task._cup_qadr[self.bottom]
            self.task.world.data.qpos[a] += 0.02
            mujoco.mj_forward(self.task.world.model, self.task.world.data)
            obs = self.task.observation()
            self.nudged = True
        return self.expert.act(obs, t_s)


def test_the_expert_looks_where_the_bottom_cup_stands_before_it_lowers_the_other(panda_task):
    seed = 3
    looking = _NudgeBottomCup(panda_task, seed, blind=False)
    res = rollout(panda_task, looking, seed=seed)
    assert looking.nudged and looking.expert.replanned and res.success and res.stage == "nested"
    blind = _NudgeBottomCup(panda_task, seed, blind=True)  # the plan made at reset: lowered 2 cm beside it
    res = rollout(panda_task, blind, seed=seed)
    assert blind.nudged and not blind.expert.replanned and not res.success
    assert res.stage == "bottom cup set down"  # the stage says where it went wrong: never over the bottom cup


def test_where_the_top_arm_waits_does_not_tell_where_the_bottom_cup_goes(panda_task):
    """The top arm's wait is drawn apart from the meeting point: a wait at a fixed offset from it let a policy read
    the bottom cup's place off its own pose and ignore the cup."""
    waits, meets = [], []
    for seed in range(40):
        panda_task.reset(seed)
        expert = panda_task.expert(np.random.default_rng(seed))
        top = panda_task.modes.index(expert.mode)
        t = expert.replan.at_s
        waits.append(np.asarray(expert.paths[top].reference(t - 0.1)[0][:2]))
        meets.append(np.asarray(expert.paths[1 - top].reference(t - 1.5)[0][:2]))  # letting go of the bottom cup
    waits, meets = np.array(waits), np.array(meets)
    waits[:, 1] -= np.sign(waits[:, 1]) * WAIT_OFFSET_M["panda"][0]  # each arm waits on its own side
    for axis in range(2):
        assert np.ptp(meets[:, axis]) > 0.03 and np.ptp(waits[:, axis]) > 0.03  # both vary
        r = np.corrcoef(waits[:, axis], meets[:, axis])[0, 1]
        assert abs(r) < 0.5, f"axis {axis}: wait and meeting point correlate (r = {r:.2f})"


def test_a_replan_without_a_state_keeps_the_plan(panda_task):
    panda_task.reset(0)
    expert = panda_task.expert(np.random.default_rng([0, 1]))
    before = expert.paths
    expert.act({}, expert.replan.at_s)  # a live leader sees no state: the plan made at reset goes on
    assert expert.paths is before and not expert.replanned and expert.replan is None
