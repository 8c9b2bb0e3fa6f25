"""SimWorld: lock-step time, target checks, determinism, joint state, real (non-weld) grasping, rendering."""

from __future__ import annotations

import numpy as np
import pytest

from dfmp.messages import JointState
from dfmp.robots.spec import get_robot_spec
from dfmp.sim.errors import SimError
from dfmp.sim.scene import build_scene
from dfmp.sim.world import SimWorld


@pytest.fixture(scope="module")
def world():
    spec = get_robot_spec("panda")
    return SimWorld(build_scene(spec, cameras=("front",)).compile(), spec)


def test_time_advances_in_exact_physics_steps(world):
    world.reset()
    assert world.time_ns == 0 and world.physics_hz == pytest.approx(500.0)
    world.step()
    assert world.time_ns == 2_000_000
    world.step_control(world.robot.q_home, [0.0], 17)
    assert world.time_ns == 36_000_000


def test_position_actuators_track_targets_and_clip_to_limits(world):
    spec = world.robot
    world.reset()
    q = spec.q_home + 0.15
    for _ in range(40):
        world.step_control(q, [0.0], 17)
    assert np.abs(world.q() - q).max() < 1e-3
    world.set_targets(spec.q_max + 1.0, [2.0])
    np.testing.assert_array_equal(world.q_target, spec.q_max)
    assert world.gripper_target[0] == 1.0


def test_bad_targets_are_refused(world):
    world.reset()
    with pytest.raises(SimError, match="finite"):
        world.set_targets(np.full(7, np.nan), [0.0])
    with pytest.raises(SimError, match="shapes"):
        world.set_targets(np.zeros(6), [0.0])
    with pytest.raises(SimError, match="n_substeps"):
        world.step_control(world.robot.q_home, [0.0], 0)


def test_joint_state_is_a_stamped_message(world):
    world.reset()
    world.step_control(world.robot.q_home, [1.0], 500)
    st = world.joint_state()
    assert isinstance(st, JointState)
    assert st.stamp_ns == world.time_ns and st.names == world.robot.joint_names
    assert st.position.shape == (7,) and st.gripper.shape == (1,)
    assert st.gripper[0] > 0.95  # closed on nothing


def test_gripper_closes_no_faster_than_its_spec(world):
    grip = world.robot.arms[0].gripper
    world.reset()
    for _ in range(10):
        world.step()  # 20 ms: the setpoint may move 2 mm of width at 0.1 m/s
    width = grip.width_m(world.gripper()[0])
    world.set_targets(world.robot.q_home, [1.0])
    for _ in range(100):  # 0.2 s
        world.step()
    closed_by = width - grip.width_m(world.gripper()[0])
    assert 0.5 * grip.max_speed * 0.2 < closed_by <= grip.max_speed * 0.2 + 1e-4


def test_same_targets_give_the_same_trajectory(world):
    rng = np.random.default_rng(0)
    targets = [world.robot.q_home + rng.uniform(-0.2, 0.2, 7) for _ in range(10)]
    runs = []
    for _ in range(2):
        world.reset()
        for q in targets:
            world.step_control(q, [0.5], 17)
        runs.append(world.data.qpos.copy())
    np.testing.assert_array_equal(runs[0], runs[1])


def test_grasp_holds_by_friction_not_by_a_weld():
    from dfmp.sim.tasks import make_task

    task = make_task("pick_place", robot="ur5")
    assert task.world.model.neq == 0  # no weld / equality constraint anywhere in the scene
    task.reset(0)
    expert = task.expert(np.random.default_rng(0))
    z_max = 0.0
    for k in range(int(4.5 * 30)):  # up to the lift above the block's start
        q, g = expert.act(task.observation(), k / 30)
        task.world.step_control(q, g, 17)
        z_max = max(z_max, task.block_pose()[2])
    assert z_max > 0.1  # lifted 8 cm off the table by the fingers alone


def test_render_front_camera(world):
    world.reset()
    img = world.render("front", (96, 96))
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8
    assert img.std() > 5  # not a blank frame
    with pytest.raises(SimError, match="front"):
        world.render("nope")


def test_scene_rejects_unknown_camera():
    with pytest.raises(SimError, match="available"):
        build_scene(get_robot_spec("ur5"), cameras=("ceiling",))
