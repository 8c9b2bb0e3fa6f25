"""Tasks and scripted experts: success, measured modes, failing actors fail, registry, CLI JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dfmp.sim.errors import SimError, UnknownTaskError
from dfmp.sim.rollout import rollout
from dfmp.sim.tasks import TASKS, make_task

SEEDS = range(6)
BIMANUAL_SEEDS = range(4)  # the two-arm episodes are twice the cost
PAIRS = [(t, r) for t in ("pick_place", "avoid") for r in ("ur5", "panda")] + [
    ("cup_stack", r) for r in ("ur5_bimanual", "panda_bimanual")
]


@pytest.fixture(scope="module", params=PAIRS, ids=str)
def task(request):
    name, robot = request.param
    return make_task(name, robot=robot)


class Hold:
    """Keeps the arms where they start, grippers open."""

    def __init__(self, task):
        self.task = task

    def act(self, obs, t_s):
        return obs["state"][: self.task.robot.n_joints], np.zeros(self.task.robot.n_arms)


def test_expert_succeeds_and_mode_is_measured(task):
    results = [rollout(task, task.expert, seed=s) for s in (SEEDS if task.n_arms == 1 else BIMANUAL_SEEDS)]
    assert all(r.success for r in results), [(r.seed, r.mode) for r in results]
    # The mode the task measured from the physics is the one the expert chose.
    assert all(r.mode == r.expert_mode for r in results)
    assert {r.mode for r in results} == set(task.modes)  # both modes show within 6 (bimanual: 4) seeds


def test_doing_nothing_fails(task):
    res = rollout(task, Hold(task), seed=0, max_steps=60)
    assert not res.success and res.mode is None


def test_rollout_is_deterministic(task):
    a = rollout(task, task.expert, seed=3, max_steps=40, record=True)
    b = rollout(task, task.expert, seed=3, max_steps=40, record=True)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert a.states.shape == (40, task.obs_dim) and a.actions.shape == (40, task.robot.action_dim_joint)


def test_reset_randomises_objects_from_the_seed(task):
    proprio = task.robot.n_joints + task.robot.n_arms
    s0 = task.reset(0)["state"][proprio:]
    s1 = task.reset(1)["state"][proprio:]
    assert not np.allclose(s0, s1)
    np.testing.assert_array_equal(task.reset(0)["state"][proprio:], s0)


def test_avoid_touching_the_obstacle_fails():
    task = make_task("avoid", robot="panda")
    task.reset(0)
    from dfmp.sim.expert import Waypoint, WaypointExpert

    straight = WaypointExpert(
        task.ik, task.world.q(), Waypoint(tuple(task.tcp_xyz()), task.avoid_yaw, 0.0, 1.0),
        [Waypoint(tuple(task.goal), task.avoid_yaw, 0.0, 2.5)], "straight",
    )
    res = rollout(task, lambda rng: straight, seed=0)
    assert task.touched and not res.success


def test_pick_place_released_outside_bin_fails():
    task = make_task("pick_place", robot="panda")
    task.reset(2)
    from dfmp.sim.expert import Waypoint, WaypointExpert

    bx, by, _ = task.block_pose()[:3]
    y = task.home_yaw
    lift_and_drop = WaypointExpert(
        task.ik, task.world.q(), Waypoint(tuple(task.tcp_xyz()), y, 0.0, 1.0),
        [
            Waypoint((bx, by, 0.15), y, 0.0, 1.5), Waypoint((bx, by, 0.022), y, 0.0, 1.0),
            Waypoint((bx, by, 0.022), y, 1.0, 0.6), Waypoint((bx, by, 0.15), y, 1.0, 1.0),
            Waypoint((bx, by, 0.15), y, 0.0, 0.5),
        ],
        "yaw0",
    )
    res = rollout(task, lambda rng: lift_and_drop, seed=2)
    assert res.mode == "yaw0" and not res.success


def test_images_in_observation():
    task = make_task("avoid", robot="ur5", cameras=("front", "wrist"), image_size=(48, 64))
    obs = task.reset(0)
    assert obs["images/front"].shape == (48, 64, 3) and obs["images/wrist"].dtype == np.uint8


def test_registry_and_bad_inputs():
    assert set(TASKS) == {"pick_place", "avoid", "cup_stack"}
    with pytest.raises(UnknownTaskError, match="pick_place"):
        make_task("stack")
    with pytest.raises(SimError, match="single-arm"):
        make_task("avoid", robot="panda_bimanual")
    with pytest.raises(SimError, match="2-arm; robot 'ur5' has 1 arms"):
        make_task("cup_stack", robot="ur5")


def test_cli_expert_json():
    from typer.testing import CliRunner

    from dfmp.cli import build_app

    res = CliRunner().invoke(build_app(), ["sim", "expert", "--task", "avoid", "--robot", "ur5", "--episodes", "2", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output.strip().splitlines()[-1])
    assert set(out) == {"success_rate", "episodes", "modes", "mode_fractions"}
    assert out["episodes"] == 2 and out["success_rate"] == 1.0 and sum(out["modes"].values()) == 2
    assert out["mode_fractions"] == {m: c / 2 for m, c in out["modes"].items()}
    bad = CliRunner().invoke(build_app(), ["sim", "expert", "--task", "nope", "--episodes", "1"])
    assert bad.exit_code == 2 and "unknown task" in bad.output


def test_robot_path_runs_the_targets_through_the_robot_nodes_interpolator():
    """``robot_path=True``: each tick's target goes through SafeDriver (safety + ruckig), as collect --fast and a
    live deploy drive the arm: deterministic, and the arm trails its targets more than the bare actuators do."""
    task = make_task("pick_place", robot="ur5")
    n = task.robot.n_joints
    a = rollout(task, task.expert, seed=3, max_steps=40, record=True, robot_path=True)
    b = rollout(task, task.expert, seed=3, max_steps=40, record=True, robot_path=True)
    np.testing.assert_array_equal(a.states, b.states)
    direct = rollout(task, task.expert, seed=3, max_steps=40, record=True)

    def lag(r):  # mean distance between a tick's target and where the arm is one tick later [rad]
        return float(np.abs(r.states[1:, :n] - r.actions[:-1, :n]).mean())

    assert lag(a) > 1.5 * lag(direct), (lag(a), lag(direct))
    q = a.states[:, :n]
    assert np.all(q >= task.robot.q_min - 1e-6) and np.all(q <= task.robot.q_max + 1e-6)
