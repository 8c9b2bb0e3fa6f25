"""A training run's wall-clock budget (``dfmp train --minutes``): how many steps fit it.

The cosine learning-rate schedule must know its length before it decays, so a budget run measures its own step
rate (validation and checkpoints included) over the first :data:`PLAN_FRACTION` of the budget, at least
:data:`PLAN_MIN_STEPS` steps, and then fixes the total: the steps done + rate × the seconds left. Until then the
total is re-estimated at every step; the learning rate hardly depends on it yet (the warm-up is linear, and 5 % into
a cosine the factor is ≥ 0.99 whichever total it ends at). Whatever the plan, the run stops at the deadline
(the trainer then checkpoints, and ``--resume`` continues to the planned total).

The clock is the caller's (seconds, monotonic), so a test can drive it. May import only the standard library.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

PLAN_FRACTION = 0.05
"""Share of the budget over which the step rate is measured before the total is fixed."""
PLAN_MIN_STEPS = 20
"""Fewest steps the rate is measured over (the first step, with its one-time costs, is not among them)."""


@dataclass
class StepBudget:
    """The steps that fit ``seconds`` of wall time counted from ``start_s`` (a reading of the caller's clock [s]).

    Call :meth:`update` after every optimizer step; :attr:`planned` is the total (None before the first estimate),
    :attr:`fixed` whether it is final.
    """

    seconds: float
    start_s: float
    planned: int | None = None
    fixed: bool = False
    _mark: tuple[int, float] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"a budget is a finite number of seconds > 0, got {self.seconds!r}")

    @property
    def deadline_s(self) -> float:
        """Clock reading [s] at which the run stops whatever the plan."""
        return self.start_s + self.seconds

    def expired(self, now_s: float) -> bool:
        return now_s >= self.deadline_s

    def update(self, step: int, now_s: float) -> int | None:
        """After optimizer step ``step`` (1-based count of steps done) at clock reading ``now_s`` [s]: the planned
        total, never below ``step`` (equal to it: stop now). The rate is measured from the first call on."""
        if self.fixed:
            return self.planned
        if self._mark is None:
            self._mark = (step, now_s)
            return self.planned
        s0, t0 = self._mark
        done, took = step - s0, now_s - t0
        if done <= 0 or took <= 0:
            return self.planned
        left = max(0.0, self.deadline_s - now_s)
        self.planned = step + int(done / took * left)
        self.fixed = done >= PLAN_MIN_STEPS and now_s - self.start_s >= PLAN_FRACTION * self.seconds
        return self.planned
