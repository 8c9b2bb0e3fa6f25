"""Lock-step eval: Wilson interval against known values, same seed -> identical result, latency and
switch modes run, boundary jerk measured, a checkpoint for another robot refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dfmp.deploy.errors import DeployError, IncompatibleCheckpointError
from dfmp.deploy.eval import EvalConfig, _jerk, evaluate, paired_difference_interval, wilson_interval


def test_failed_episodes_are_counted_by_the_furthest_stage_they_reached():
    from dfmp.deploy.eval import EpisodeResult, EvalResult

    def ep(success, stage):
        return EpisodeResult(0, success, None, 10, 1, 0.0, 0.0, 0, stage)

    eps = [ep(False, None), ep(False, "lifted"), ep(False, "lifted"), ep(False, "nested"), ep(True, "nested")]
    res = EvalResult(0.2, 5, (0.0, 1.0), {}, 0.0, 0.0, 0.0, "replace", 0, eps, stages=("lifted", "set down", "nested"))
    assert res.failed_at() == {"none": 1, "lifted": 2, "nested": 1}  # in stage order; a success is not a failure
    assert list(res.failed_at()) == ["none", "lifted", "nested"] and res.to_json()["failed_at"] == res.failed_at()
    plain = EvalResult(0.2, 5, (0.0, 1.0), {}, 0.0, 0.0, 0.0, "replace", 0, eps)  # a task without stages
    assert plain.failed_at() == {} and "failed_at" not in plain.to_json()


def test_wilson_interval_matches_reference_values():
    # reference: statsmodels proportion_confint(45, 50, method="wilson") = (0.7864, 0.9565)
    lo, hi = wilson_interval(45, 50)
    assert lo == pytest.approx(0.7864, abs=1e-4) and hi == pytest.approx(0.9565, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(1 - hi) and lo == pytest.approx(0.2366, abs=1e-4)
    with pytest.raises(DeployError):
        wilson_interval(11, 10)


def outcomes(a: int, b: int, c: int, d: int) -> tuple[list[bool], list[bool]]:
    """Paired outcomes: a both pass, b first only, c second only, d neither."""
    return [True] * (a + b) + [False] * (c + d), [True] * a + [False] * b + [True] * c + [False] * d


def test_paired_difference_interval_uses_the_pairing():
    first, second = outcomes(27, 31, 16, 26)  # the counts of a measured DFMP vs flow comparison, 100 episodes
    delta, lo, hi = paired_difference_interval(first, second)
    assert delta == pytest.approx(0.15) and 0 < lo < delta < hi < 1
    assert wilson_interval(58, 100)[0] < wilson_interval(43, 100)[1]  # unpaired, the two intervals overlap
    back = paired_difference_interval(second, first)  # swapping the policies mirrors the interval
    assert back == pytest.approx((-delta, -hi, -lo))
    same = paired_difference_interval(first, first)
    assert same[0] == 0 and same[1] < 0 < same[2] and same[2] - same[1] < 0.05  # the same outcomes: no difference
    # with a d = b c (no correlation) it is Newcombe's hybrid score interval of two independent rates
    delta, lo, hi = paired_difference_interval(*outcomes(10, 10, 10, 10))
    (l1, u1), (l2, u2) = wilson_interval(20, 40), wilson_interval(20, 40)
    assert lo == pytest.approx(-((0.5 - l1) ** 2 + (u2 - 0.5) ** 2) ** 0.5)
    assert hi == pytest.approx(((u1 - 0.5) ** 2 + (0.5 - l2) ** 2) ** 0.5)
    assert paired_difference_interval(*outcomes(0, 50, 0, 0))[1] > 0.85  # one always passes, the other never
    with pytest.raises(DeployError, match="same episodes"):
        paired_difference_interval([True], [True, False])


def test_jerk_is_the_third_difference():
    dt = 0.1
    t = np.arange(10) * dt
    q = (t**3)[:, None] * np.array([1.0, 0.0])  # q''' = 6 everywhere
    b, i = _jerk(q, [5], dt)
    assert b == pytest.approx(6.0) and i == pytest.approx(6.0)
    q2 = q.copy()
    q2[5:, 0] += 0.01  # a step between ticks 4 and 5: third differences 6 + 10, 6 - 20, 6 + 10 [rad/s³]
    b2, i2 = _jerk(q2, [5], dt)
    assert b2 == pytest.approx(16.0) and i2 == pytest.approx(6.0)


@pytest.fixture(scope="module")
def avoid_policy(avoid_run):
    import torch

    from dfmp.train.inference import InferencePolicy

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batch-1 inference on 2 shared cores: extra threads only contend
    yield InferencePolicy.load(avoid_run, device="cpu")
    torch.set_num_threads(threads)


def test_same_seed_same_result_and_json_shape(avoid_policy):
    cfg = EvalConfig(episodes=2, seed=5, max_steps=24)
    a, b = evaluate(avoid_policy, cfg), evaluate(avoid_policy, cfg)
    ja, jb = a.to_json(), b.to_json()
    assert ja.pop("inference_ms_p50") > 0 and jb.pop("inference_ms_p50") > 0  # wall time: the one figure that may differ
    assert json.dumps(ja) == json.dumps(jb)
    assert a.per_episode == b.per_episode
    assert [r.seed for r in a.per_episode] == [r.seed for r in b.per_episode]
    j = a.to_json()
    assert set(j) >= {"success_rate", "episodes", "ci95", "modes", "per_episode"} and j["episodes"] == 2
    assert [(e["seed"], e["success"], e["chunks"]) for e in j["per_episode"]] == [(r.seed, r.success, r.chunks) for r in a.per_episode]
    assert all(r.chunks == 3 for r in a.per_episode)  # ticks 0, 8, 16 with T_a = 8
    other = evaluate(avoid_policy, EvalConfig(episodes=2, seed=6, max_steps=24))
    assert [r.seed for r in other.per_episode] != [r.seed for r in a.per_episode]


def test_robot_path_eval_is_deterministic_and_moves_the_arm_differently(avoid_policy, monkeypatch):
    """``robot_path``: the same episodes through the robot node's safety layer and interpolator, with deploy's
    safety settings (no stream feed-forward under a policy), the same seed twice the same result."""
    import dfmp.sim.rollout as ro
    from dfmp.deploy.controller import FEEDFORWARD_GAP_S

    seen = []
    make = ro.sim_robot
    monkeypatch.setattr(ro, "sim_robot", lambda task, safety=None: seen.append(safety) or make(task, safety))
    cfg = EvalConfig(episodes=2, seed=5, max_steps=24, robot_path=True)
    a, b = evaluate(avoid_policy, cfg), evaluate(avoid_policy, cfg)
    assert a.per_episode == b.per_episode and a.to_json()["robot_path"] is True
    assert len(seen) == 4 and all(s.feedforward_gap_s == FEEDFORWARD_GAP_S == 0.0 for s in seen)
    direct = evaluate(avoid_policy, EvalConfig(episodes=2, seed=5, max_steps=24))
    assert direct.to_json()["robot_path"] is False
    assert [r.seed for r in direct.per_episode] == [r.seed for r in a.per_episode]
    assert a.jerk_interior != direct.jerk_interior  # the arm (so the observations and the chunks) moved otherwise


def test_fast_path_eval_same_seed_same_episodes(avoid_run):
    """The eval default (``FAST_DTYPE``, ``FAST_COMPILE``: a compiled U-Net on a CPU) warms up before the task
    and gives the same episodes for the same seed, twice."""
    import torch

    from dfmp.train.inference import FAST_COMPILE, FAST_DTYPE, InferencePolicy

    torch.set_num_threads(1)
    policy = InferencePolicy.load(avoid_run, device="cpu", dtype=FAST_DTYPE, compile=FAST_COMPILE)
    assert policy.compiled and policy.dtype == "fp32"  # a tiny network stays fp32 on any CPU
    cfg = EvalConfig(episodes=2, seed=5, max_steps=24)
    a, b = evaluate(policy, cfg), evaluate(policy, cfg)
    assert a.per_episode == b.per_episode and a.success_rate == b.success_rate
    assert all(r.chunks == 3 for r in a.per_episode)


def test_latency_and_switch_modes_run(avoid_policy):
    for switch in ("prefix", "replace", "ensemble"):
        r = evaluate(avoid_policy, EvalConfig(episodes=1, seed=1, max_steps=20, latency_steps=2, switch=switch))
        ep = r.per_episode[0]
        assert ep.holds == 2  # nothing to command until the first chunk arrives 2 ticks late
        assert np.isfinite(r.jerk_boundary) and r.jerk_boundary > 0


def test_refuses_a_checkpoint_for_another_robot(avoid_policy):
    with pytest.raises(IncompatibleCheckpointError, match="panda"):
        evaluate(avoid_policy, EvalConfig(episodes=1, robot="panda"))
    with pytest.raises(DeployError, match="switch"):
        EvalConfig(switch="blend")


def test_video_of_the_first_episodes(avoid_policy, tmp_path):
    import cv2

    evaluate(avoid_policy, EvalConfig(episodes=2, seed=0, max_steps=6, video_dir=tmp_path, video_episodes=1))
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["episode_000.mp4"]
    cap = cv2.VideoCapture(str(tmp_path / files[0]))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 6


class _ReplayPolicy:
    """Stand-in with the policy's predict signature: answers a window with the recorded expert actions
    from the window's first step on (a0 aligned with o0, as trained) — an oracle for the timeline."""

    def __init__(self, actions: np.ndarray, obs_dim: int = 10) -> None:
        from types import SimpleNamespace

        self.actions = actions
        self.shapes = SimpleNamespace(T_o=2, T_p=16, T_a=8, obs_dim=obs_dim, action_dim=actions.shape[1], cameras=(),
                                      image_size=(96, 96))

    def predict(self, obs_window, generator=None, **kw):
        k = int(round(self.stamp_ns / 33_333_333))
        idx = np.clip(np.arange(k - 1, k + 15), 0, len(self.actions) - 1)
        return self.actions[idx].astype(np.float32)


@pytest.mark.parametrize("task_name, robot", [("avoid", "ur5"), ("cup_stack", "panda_bimanual")])
def test_recorded_expert_replayed_as_chunks_succeeds_smoothly(task_name, robot):
    """The timeline end to end: the expert's own actions, cut into chunks stamped by observation time,
    scheduled and commanded by the deploy components, redo the expert's success with its smoothness
    (two arms: 16-D actions in per-arm blocks, split back per arm by the controller)."""
    from dfmp.deploy.controller import Controller, ControllerConfig
    from dfmp.deploy.eval import PolicyActor
    from dfmp.deploy.runner import PolicyRunner
    from dfmp.deploy.scheduler import SchedulerConfig
    from dfmp.sim.rollout import rollout
    from dfmp.sim.tasks import make_task

    task = make_task(task_name, robot=robot)
    expert = rollout(task, task.expert, seed=2, record=True)
    assert expert.success
    oracle = _ReplayPolicy(expert.actions, task.obs_dim)
    runner = PolicyRunner(oracle, 33_333_333)
    infer = runner.infer

    def stamped(window, prefix=None):
        oracle.stamp_ns = window.stamp_ns
        return infer(window, prefix)

    runner.infer = stamped
    ctrl = Controller(task.robot, ControllerConfig(chunk_timeout_s=3600.0, scheduler=SchedulerConfig(mode="replace")), ik=task.ik)
    actor = PolicyActor(runner, ctrl, task.robot)
    res = rollout(task, actor, seed=2)
    task.close()
    assert res.success and res.mode == expert.mode
    q = np.stack(actor.q_log)
    np.testing.assert_allclose(q[: len(expert.actions)], task.robot.split_action(expert.actions[: len(q)])[0], atol=1e-5)
    b, i = _jerk(q, actor.boundaries, 1 / 30)
    assert len(actor.boundaries) >= 3 and b < 5 * max(i, 1.0)  # no step at chunk boundaries
