"""Policy runner: stamp-aligned windows, chunks stamped with the observation they answer, token-prefix
inpainting through a real (tiny) DFMP, seeded determinism, refusal of checkpoints that do not fit, async worker."""

from __future__ import annotations

import numpy as np
import pytest

from dfmp.deploy.errors import DeployError, IncompatibleCheckpointError
from dfmp.deploy.runner import AsyncRunner, ObservationBuffer, PolicyRunner, check_policy_fits, state_vector
from dfmp.deploy.scheduler import Prefix
from dfmp.messages import ActionSpace, JointState

DT = 33_333_333


def test_window_aligns_by_stamp_with_hold_and_edge_padding():
    buf = ObservationBuffer(T_o=3, dt_ns=DT, cameras=("front",))
    assert buf.window() is None
    for k in range(40):  # states at 500 Hz: value = stamp in ms
        t = 10_000_000 + k * 2_000_000
        buf.add_state(t, np.array([t / 1e6]))
    assert buf.window() is None  # waits for the camera
    buf.add_image("front", 50_000_000, np.full((4, 4, 3), 7, np.uint8))
    buf.add_image("front", 85_000_000, np.full((4, 4, 3), 9, np.uint8))
    w = buf.window()
    assert w.stamp_ns == 88_000_000
    np.testing.assert_array_equal(w.stamps_ns, [88_000_000 - 2 * DT, 88_000_000 - DT, 88_000_000])
    # each step: the newest sample at or before its time; before the first sample: the first one
    np.testing.assert_allclose(w.state[:, 0], [20.0, 54.0, 88.0])
    assert w.images["front"][:, 0, 0, 0].tolist() == [7, 7, 9]
    early = buf.window(at_ns=12_000_000)
    np.testing.assert_allclose(early.state[:, 0], [10.0, 10.0, 12.0])
    buf.add_state(200_000_000, np.array([np.nan]))
    assert buf.counters["state_nonfinite"] == 1 and buf.window().stamp_ns == 88_000_000


def test_state_vector_is_joints_then_gripper():
    js = JointState(5, ("a", "b"), [0.1, 0.2], [0, 0], [0, 0], [0.7])
    np.testing.assert_allclose(state_vector(js), [0.1, 0.2, 0.7])


def _window(stamp_ns=1_000 * DT, q=None):
    buf = ObservationBuffer(2, DT)
    q = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0, 0.0]) if q is None else q
    buf.add_state(stamp_ns - DT, q)
    buf.add_state(stamp_ns, q + 0.01)
    return buf.window()


def test_chunk_answers_the_window_and_is_seeded(tiny_policy):
    r1, r2 = PolicyRunner(tiny_policy, DT, seed=3), PolicyRunner(tiny_policy, DT, seed=3)
    w = _window()
    a, b = r1.infer(w), r2.infer(w)
    c = a.chunk
    assert c.stamp_ns == w.stamp_ns and c.start_offset == -1 and c.dt_ns == DT
    assert c.time_of(1) == w.stamp_ns  # row T_o - 1 is the action for the newest observation
    assert c.actions.shape == (16, 7) and c.seq == 0 and r1.infer(w).chunk.seq == 1
    np.testing.assert_array_equal(c.actions, b.chunk.actions)
    assert a.latency_s > 0


@pytest.fixture
def unsmoothed_policy(tiny_run):
    """The tiny policy with its decoded chunks as drawn: ``decode_smooth`` low-passes the clamped rows along with the
    rest (by design: the first free rows then continue them without the clamped tokens' quantization seam)."""
    from dfmp.train.inference import InferencePolicy

    policy = InferencePolicy.load(tiny_run, device="cpu")
    policy.set_sampling({"decode_smooth": 0.0})
    return policy


def test_prefix_clamps_the_known_actions(unsmoothed_policy):
    runner = PolicyRunner(unsmoothed_policy, DT, seed=0)
    w = _window()
    norm = unsmoothed_policy.normalizers["action"]
    lo, hi = norm.min.numpy(), norm.max.numpy()
    rng = np.random.default_rng(0)
    known = 5
    acts = (lo + rng.uniform(0.1, 0.9, (16, 7)) * (hi - lo)).astype(np.float32)
    mask = np.arange(16) < known
    res = runner.infer(w, Prefix(acts, mask, known))
    assert res.prefix_steps == known
    vocab = unsmoothed_policy.policy.vocab_size
    tol = (hi - lo) / 2 * (2.0 / vocab) * 0.51 + 1e-5  # half a bin of the Bin tokenizer, in robot units
    err = np.abs(res.chunk.actions[:known] - acts[:known])
    assert np.all(err <= tol), (err.max(axis=0), tol)
    free = runner.infer(w).chunk.actions[:known]
    assert np.abs(free - acts[:known]).max() > tol.max()  # without the prefix the sampler does not land there


def test_refuses_checkpoints_that_do_not_fit(tiny_policy):
    check_policy_fits(tiny_policy, "ur5", ActionSpace.JOINT, 7, obs_dim=7, cameras=())
    with pytest.raises(IncompatibleCheckpointError, match="robot: the checkpoint has 'ur5', this robot needs 'panda'"):
        check_policy_fits(tiny_policy, "panda", ActionSpace.JOINT, 8)
    with pytest.raises(IncompatibleCheckpointError, match="action_space.*'ee'.*action_dim.*16"):
        check_policy_fits(tiny_policy, "ur5", ActionSpace.EE, 16)
    with pytest.raises(IncompatibleCheckpointError, match="obs_dim: the checkpoint has 7"):
        check_policy_fits(tiny_policy, "ur5", ActionSpace.JOINT, 7, obs_dim=10)
    with pytest.raises(DeployError, match="prefix has shape"):
        PolicyRunner(tiny_policy, DT).infer(_window(), Prefix(np.zeros((3, 7), np.float32), np.ones(3, bool), 3))


def test_async_worker_computes_while_the_caller_goes_on(tiny_policy):
    with AsyncRunner(PolicyRunner(tiny_policy, DT, seed=1)) as worker:
        w = _window()
        assert worker.submit(w)
        assert not worker.submit(w)  # one job at a time
        res = worker.poll(timeout_s=30.0)
        assert res is not None and res.chunk.stamp_ns == w.stamp_ns and not worker.busy
        assert worker.poll() is None
    sync = PolicyRunner(tiny_policy, DT, seed=1).infer(w)
    np.testing.assert_array_equal(res.chunk.actions, sync.chunk.actions)


def test_policies_declare_prefix_support(tiny_policy, diffusion_policy):
    """DFMP says it can continue a plan, the diffusion baseline says it cannot (no duck typing): handed a
    prefix anyway, the runner does not use it and counts that; asking the baseline for one is refused."""
    from dfmp.train.errors import TrainError

    assert tiny_policy.supports_prefix and not diffusion_policy.supports_prefix
    runner = PolicyRunner(diffusion_policy, DT, seed=0)
    acts = np.zeros((16, 7), np.float32)
    res = runner.infer(_window(), Prefix(acts, np.arange(16) < 4, 4))
    assert res.prefix_steps == 0 and runner.counters["prefix_unsupported"] == 1
    with pytest.raises(TrainError, match="the diffusion policy cannot continue a plan"):
        diffusion_policy.prefix(acts, 4)
    tokens, mask = tiny_policy.prefix(acts, 4)
    assert tokens.shape == mask.shape and 0 < int(mask.sum()) < mask.numel()


def test_launch_refuses_prefix_for_a_policy_without_it(diffusion_run):
    """The mode is resolved from the checkpoint before any process starts."""
    from dfmp.deploy.nodes import launch

    with pytest.raises(DeployError, match="the diffusion policy cannot continue a plan"):
        launch("t", diffusion_run, sim_task=None, host="127.0.0.1", switch="prefix")
