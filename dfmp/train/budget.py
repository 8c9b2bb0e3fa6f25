"""A training run's wall-clock budget (``dfmp train --minutes``): how many steps fit it.

The cosine learning-rate schedule must know its length. A budget run plans it from its own step rate (validation and
checkpoints included): after every step the total is the steps done + the mean rate since the first step × the
seconds left, and the schedule follows the current total. So when the machine slows down (or speeds up) the rest of
the cosine is compressed (or stretched) to end at the deadline; early re-plans move the learning rate little (the
warm-up is linear, and 5 % into a cosine the factor is ≥ 0.99 whichever total it ends at), late ones little in
absolute terms (the rate is small by then). Once the time is up the plan is the steps done, so the run ends there
(a step that outlasts the deadline ends it with the cosine not quite at zero). The plan is *measured* once
:data:`PLAN_MIN_STEPS` steps and :data:`PLAN_FRACTION` of the budget have passed (the trainer logs it then).

The clock is the caller's (seconds, monotonic), so a test can drive it. May import only the standard library.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

PLAN_FRACTION = 0.05
"""Share of the budget after which the plan counts as measured (logged)."""
PLAN_MIN_STEPS = 20
"""Fewest steps the rate is measured over before the plan counts as measured (the first step, with its one-time
costs, is not among them)."""


@dataclass
class StepBudget:
    """The steps that fit ``seconds`` of wall time counted from ``start_s`` (a reading of the caller's clock [s]).

    Call :meth:`update` after every optimizer step; :attr:`planned` is the total (None before the first estimate),
    :attr:`measured` whether the rate has been measured long enough to trust it.
    """

    seconds: float
    start_s: float
    planned: int | None = None
    measured: bool = False
    _mark: tuple[int, float] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"a budget is a finite number of seconds > 0, got {self.seconds!r}")

    @property
    def deadline_s(self) -> float:
        """Clock reading [s] at which the time is up."""
        return self.start_s + self.seconds

    def update(self, step: int, now_s: float) -> int | None:
        """After optimizer step ``step`` (the count of steps done) at clock reading ``now_s`` [s]: the planned total,
        never below ``step`` (equal to it: the time is up, stop now). The rate is measured from the first call on."""
        if self._mark is None:
            self._mark = (step, now_s)
            return self.planned
        s0, t0 = self._mark
        done, took = step - s0, now_s - t0
        if done <= 0 or took <= 0:
            return self.planned
        left = max(0.0, self.deadline_s - now_s)
        self.planned = step + int(done / took * left)
        self.measured = self.measured or (done >= PLAN_MIN_STEPS and now_s - self.start_s >= PLAN_FRACTION * self.seconds)
        return self.planned
