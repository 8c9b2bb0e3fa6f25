"""When the policy node asks for the next chunk: every T_a steps, earlier when chunks land late (so the plan
never runs out while the next chunk is computed)."""

from __future__ import annotations

import numpy as np

from dfmp.deploy.nodes import PolicyService
from dfmp.deploy.runner import AsyncRunner, PolicyRunner
from dfmp.deploy.scheduler import request_period_steps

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
