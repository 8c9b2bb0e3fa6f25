"""When the policy node asks for the next chunk: every T_a steps, earlier when chunks land late (so the plan
never runs out while the next chunk is computed)."""

from __future__ import annotations

import numpy as np

from dfmp.deploy.nodes import PolicyService
from dfmp.deploy.runner import AsyncRunner, PolicyRunner
from dfmp.deploy.scheduler import ChunkScheduler, SchedulerConfig, SwitchMode, request_period_steps
from dfmp.messages import ActionChunk

DT = 33_333_333
MS = 1_000_000


def test_request_period_is_T_a_until_the_next_chunk_would_land_too_late():
    # T_p 16, T_o 2 (start offset -1): a chunk plans 14 steps past its observation; land a step early
    period = [request_period_steps(8, 16, -1, d * MS, 10 * MS, DT) for d in (0, 150, 190, 200, 230, 300, 450, 2000)]
    assert period == [8, 8, 7, 7, 6, 4, 1, 1]
    for d in range(0, 1000, 7):  # whenever it can, the next chunk lands with a step to spare
        r = request_period_steps(8, 16, -1, d * MS, 10 * MS, DT)
        assert 1 <= r <= 8
        if r > 1:
            assert r * DT + (d + 10) * MS <= 14 * DT


def _feed(svc: PolicyService, q: np.ndarray, first: int, last: int) -> None:
    for k in range(first, last + 1):
        svc.buffer.add_state(k * DT, q)


def test_service_asks_earlier_once_it_measured_late_chunks(tiny_policy):
    q = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0, 0.0])
    with AsyncRunner(PolicyRunner(tiny_policy, DT, seed=0)) as worker:
        svc = PolicyService(worker, latency_margin_s=0.01)
        _feed(svc, q, 100, 101)
        assert svc.period_steps == 8
        assert svc.maybe_request(101 * DT)
        chunk = None
        while chunk is None:
            chunk = svc.poll(101 * DT + 300 * MS)  # it reached the controller 300 ms after its observation
        assert chunk.stamp_ns == 101 * DT and svc.delay_ns == 300 * MS
        assert svc.period_steps == 4
        _feed(svc, q, 102, 104)
        assert not svc.maybe_request(104 * DT)  # 3 steps later: not yet
        _feed(svc, q, 105, 105)
        assert svc.maybe_request(105 * DT)  # 4 steps, not T_a = 8


def test_a_blending_service_gives_the_eased_plan_the_controller_executes_as_prefix(tiny_policy):
    """With a switch blend the controller's command eases onto a new chunk; the service's mirror, stepped once per
    control step by poll(), eases the same way, so the prefix it hands the next inference is what the arm did."""
    d = int(tiny_policy.shapes.action_dim)
    old = ActionChunk(0, DT, np.zeros((16, d)), start_offset=-1, seq=0)
    new = ActionChunk(8 * DT, DT, np.ones((16, d)), start_offset=-1, seq=1)
    with AsyncRunner(PolicyRunner(tiny_policy, DT, seed=0)) as worker:
        blended, plain = PolicyService(worker, SwitchMode.PREFIX, blend_steps=4), PolicyService(worker, SwitchMode.PREFIX)
        controller = ChunkScheduler(SchedulerConfig(mode=SwitchMode.PREFIX, blend_steps=4), d)
        for sched in (blended.mirror, plain.mirror, controller):
            sched.add(old)
        for k in range(11):
            if k == 8:
                for sched in (blended.mirror, plain.mirror, controller):
                    sched.add(new)
            controller.action_at(k * DT)
            for svc in (blended, plain):
                assert svc.poll(k * DT) is None  # nothing was asked of the worker
        want = controller.prefix_for(9 * DT, DT, 16, 12 * DT)
        got = blended.mirror.prefix_for(9 * DT, DT, 16, 12 * DT)
        assert got.known_steps == want.known_steps == 4
        np.testing.assert_allclose(got.actions, want.actions, atol=1e-12)
        assert 0 < want.actions[0, 0] < 1  # mid-ramp: the unblended mirror would claim the new plan at once
        assert plain.mirror.prefix_for(9 * DT, DT, 16, 12 * DT).actions[0, 0] == 1.0
