"""Rate loop on a simulated clock: drift-free ticks, overruns counted, missed ticks skipped."""

import pytest

from dfmp.clock import SimClock, WallClock
from dfmp.rate import RateLoop


def test_ticks_are_drift_free_on_sim_clock():
    clock = SimClock(start_ns=1_000)
    loop = RateLoop(30.0, clock)
    due = [loop.sleep().due_ns for _ in range(301)]
    period = loop.period_ns
    assert period == 33_333_333
    assert due == [1_000 + k * period for k in range(301)]
    assert loop.stats().overruns == 0 and loop.stats().jitter_max_ms == 0.0


def test_work_inside_a_period_is_absorbed_and_overruns_are_counted():
    clock = SimClock()
    loop = RateLoop(100.0, clock)  # 10 ms period
    loop.sleep()
    clock.advance_ns(4_000_000)  # 4 ms of work: on time
    r1 = loop.sleep()
    assert (r1.index, r1.overrun, r1.due_ns) == (1, False, 10_000_000)
    clock.advance_ns(13_000_000)  # 13 ms of work: ends at 23 ms, tick 2 (20 ms) is late
    r2 = loop.sleep()
    assert r2.overrun and r2.skipped == 0 and r2.due_ns == 20_000_000
    r3 = loop.sleep()  # back on schedule at 30 ms, not 33 ms
    assert r3.due_ns == 30_000_000 and not r3.overrun
    clock.advance_ns(35_000_000)  # at 65 ms: ticks 4 (40 ms) and 5 (50 ms) are gone
    r4 = loop.sleep()
    assert r4.overrun and r4.skipped == 2 and r4.due_ns == 60_000_000
    s = loop.stats()
    assert (s.overruns, s.skipped) == (2, 2)


def test_invalid_rate():
    with pytest.raises(ValueError, match="hz must be > 0"):
        RateLoop(0.0)


def test_sim_clock_never_goes_back():
    c = SimClock(5)
    c.sleep_until_ns(3)
    assert c.now_ns() == 5
    with pytest.raises(ValueError):
        c.advance_ns(-1)


def test_wall_clock_loop_keeps_its_schedule():
    loop = RateLoop(500.0, WallClock())
    first = loop.sleep()
    for _ in range(50):
        r = loop.sleep()
    # tick k is due exactly k periods after the first, whatever each wake-up cost (a loaded machine
    # may skip ticks, which moves k on but never shifts the schedule)
    assert r.due_ns - first.due_ns == r.index * loop.period_ns
    assert r.index == 50 + loop.stats().skipped
