"""Chunk scheduler: time indexing, stale/no-chunk, refusals, ACT ensembling, prefix for inpainting."""

from __future__ import annotations

import numpy as np
import pytest

from dfmp.deploy.errors import DeployError
from dfmp.deploy.scheduler import ChunkScheduler, SchedulerConfig, ScheduleStatus, SwitchMode
from dfmp.messages import ActionChunk

DT = 33_333_333


def ramp_chunk(stamp_ns: int, seq: int, T: int = 16, D: int = 3, start_offset: int = -1, base: float = 0.0) -> ActionChunk:
    """Action i = base + time_of(i) in seconds on every dim: the plan value is known at any time."""
    t = (stamp_ns + (start_offset + np.arange(T)) * DT) / 1e9
    return ActionChunk(stamp_ns, DT, np.repeat((base + t)[:, None], D, 1), start_offset=start_offset, seq=seq)


def test_indexes_by_chunk_time_not_arrival():
    s = ChunkScheduler(SchedulerConfig(mode=SwitchMode.REPLACE))
    stamp = 10 * DT
    c = ramp_chunk(stamp, seq=1)
    s.add(c)
    # at the observation's own time the action is a[T_o - 1] = a[1] (start_offset = -1)
    out = s.action_at(stamp)
    assert out.status is ScheduleStatus.OK and out.new_chunk and out.chunk_seq == 1
    np.testing.assert_allclose(out.action, c.actions[1], atol=1e-6)
    assert out.index == pytest.approx(1.0)
    # 80 ms of "inference latency" later: the plan is where the clock is, not restarted at a0
    late = stamp + 80_000_000
    out = s.action_at(late)
    np.testing.assert_allclose(out.action, np.full(3, late / 1e9), atol=1e-6)
    assert not out.new_chunk and out.age_ns == 80_000_000


def test_interpolation_and_hold_modes():
    c = ActionChunk(0, DT, np.array([[0.0], [1.0], [2.0]]), start_offset=0, seq=0)
    lin = ChunkScheduler(SchedulerConfig(interpolate=True))
    zoh = ChunkScheduler(SchedulerConfig(interpolate=False))
    lin.add(c)
    zoh.add(c)
    assert lin.action_at(DT // 4).action[0] == pytest.approx(0.25, abs=1e-6)
    assert zoh.action_at(DT // 4).action[0] == 0.0
    # the last action is held through its own period, then the plan is stale
    assert lin.action_at(2 * DT + DT // 2).action[0] == 2.0
    out = lin.action_at(3 * DT + 1)
    assert out.status is ScheduleStatus.STALE and out.action is None


def test_no_chunk_and_stale():
    s = ChunkScheduler()
    assert s.action_at(0).status is ScheduleStatus.NO_CHUNK
    s.add(ramp_chunk(0, 0, T=4, start_offset=0))
    assert s.action_at(3 * DT).status is ScheduleStatus.OK
    assert s.action_at(4 * DT).status is ScheduleStatus.STALE
    assert s.newest is None  # dropped once it ended


def test_refuses_nonfinite_wrong_dim_and_out_of_order():
    s = ChunkScheduler(action_dim=3)
    bad = ramp_chunk(DT, 0).actions.copy()
    bad[5, 1] = np.nan
    assert not s.add(ActionChunk(DT, DT, bad))
    assert not s.add(ramp_chunk(DT, 1, D=4))
    inf = ramp_chunk(DT, 2).actions.copy()
    inf[0, 0] = np.inf
    assert not s.add(ActionChunk(DT, DT, inf))
    assert s.add(ramp_chunk(5 * DT, 3))
    assert not s.add(ramp_chunk(4 * DT, 4))  # answers an older observation than the newest kept
    assert dict(s.counters) == {"nonfinite": 2, "wrong_dim": 1, "accepted": 1, "out_of_order": 1}
    assert s.action_at(5 * DT).chunk_seq == 3


def test_replace_switches_to_newest_covering_chunk():
    s = ChunkScheduler(SchedulerConfig(mode=SwitchMode.REPLACE))
    s.add(ramp_chunk(0, 0, base=0.0))
    s.add(ramp_chunk(8 * DT, 1, base=10.0))
    assert s.action_at(7 * DT).chunk_seq == 1  # the newer one covers from 7·dt (start_offset -1)
    assert s.action_at(7 * DT).action[0] == pytest.approx(10.0 + 7 * DT / 1e9, abs=1e-5)
    assert s.action_at(6 * DT + DT // 2).chunk_seq == 0


def test_ensemble_matches_act_weights():
    m = 0.5
    s = ChunkScheduler(SchedulerConfig(mode=SwitchMode.ENSEMBLE, ensemble_decay=m))
    chunks = [ramp_chunk(k * 4 * DT, k, base=float(k)) for k in range(3)]
    for c in chunks:
        s.add(c)
    t = 9 * DT  # inside all three: covers [k·4·dt - dt, k·4·dt + 15·dt)
    vals = np.array([k + t / 1e9 for k in range(3)])
    w = np.exp(-m * np.arange(3))  # ACT: w_0 is the oldest prediction
    out = s.action_at(t)
    assert out.n_chunks == 3 and out.chunk_seq == 2
    np.testing.assert_allclose(out.action, np.full(3, (w * vals).sum() / w.sum()), atol=1e-5)


def test_prefix_for_gives_the_plan_until_the_new_chunk_takes_over():
    s = ChunkScheduler()
    c = ramp_chunk(0, 0, T=16)
    s.add(c)
    obs = 8 * DT
    first = obs - DT  # new chunk's start_offset = -1
    p = s.prefix_for(first, DT, 16, until_ns=obs + 2 * DT)
    assert p.known_steps == 4  # times obs-dt, obs, obs+dt, obs+2dt
    assert p.mask.tolist() == [True] * 4 + [False] * 12
    np.testing.assert_allclose(p.actions[:4, 0], (first + np.arange(4) * DT) / 1e9, atol=1e-6)
    np.testing.assert_allclose(p.actions[4:], np.repeat(p.actions[3:4], 12, 0))
    # a plan that ends before `until` gives only what it covers
    p2 = s.prefix_for(13 * DT, DT, 16, until_ns=20 * DT)
    assert p2.known_steps == 2  # the plan covers [-dt, 15 dt): rows at 13 dt and 14 dt
    assert ChunkScheduler(action_dim=3).prefix_for(0, DT, 16, DT).known_steps == 0


def _replace_outputs(blend_steps: int, ticks: range) -> np.ndarray:
    """Outputs (len(ticks),) of dim 0 for a plan at 0 replaced by one at 1.0 that covers from 7·dt."""
    s = ChunkScheduler(SchedulerConfig(mode=SwitchMode.REPLACE, blend_steps=blend_steps))
    s.add(ActionChunk(0, DT, np.zeros((16, 1)), start_offset=-1, seq=0))
    out = []
    for k in ticks:
        if k == 8:
            s.add(ActionChunk(8 * DT, DT, np.ones((16, 1)), start_offset=-1, seq=1))
        out.append(s.action_at(k * DT).action[0])
    return np.array(out)


def test_blend_eases_a_switch_over_blend_steps_with_a_cosine():
    ticks = range(4, 20)
    sharp, eased = _replace_outputs(0, ticks), _replace_outputs(4, ticks)
    assert sharp.tolist() == [0.0] * 4 + [1.0] * 12  # the jump of a plain switch at tick 8
    # from the last command (0 at tick 7, switch at tick 8): 1 - (1 + cos(pi s)) / 2, s = (k - 7) / 4
    s = np.clip((np.arange(4, 20) - 7) / 4, 0.0, 1.0)
    np.testing.assert_allclose(eased[4:], (1 - 0.5 * (1 + np.cos(np.pi * s)))[4:], atol=1e-12)
    assert eased[:4].tolist() == [0.0] * 4 and eased[-8:].tolist() == [1.0] * 8  # the new plan, exactly, from tick 11
    jerk = lambda q: np.abs(np.diff(q, 3)).max()  # noqa: E731
    assert jerk(eased) < jerk(sharp) / 4


def test_blend_keeps_a_continuing_plan_and_is_off_for_ensemble():
    # a new chunk that continues the plan (the same ramp) is passed through untouched
    s = ChunkScheduler(SchedulerConfig(mode=SwitchMode.PREFIX, blend_steps=6))
    s.add(ramp_chunk(0, 0))
    a = [s.action_at(k * DT).action[0] for k in range(8)]
    s.add(ramp_chunk(8 * DT, 1))
    a += [s.action_at(k * DT).action[0] for k in range(8, 20)]
    np.testing.assert_allclose(a, np.arange(20) * DT / 1e9, atol=1e-9)
    # the plan given to the next chunk as its prefix is the eased one the robot executes
    b = ChunkScheduler(SchedulerConfig(mode=SwitchMode.REPLACE, blend_steps=4))
    b.add(ActionChunk(0, DT, np.zeros((16, 1)), start_offset=-1, seq=0))
    b.action_at(7 * DT)
    b.add(ActionChunk(8 * DT, DT, np.ones((16, 1)), start_offset=-1, seq=1))
    b.action_at(8 * DT)
    np.testing.assert_allclose(b.prefix_for(8 * DT, DT, 4, 11 * DT).actions[:, 0],
                               1 - 0.5 * (1 + np.cos(np.pi * np.arange(1, 5) / 4)), atol=1e-12)
    e = ChunkScheduler(SchedulerConfig(mode=SwitchMode.ENSEMBLE, blend_steps=4))
    e.add(ramp_chunk(0, 0, base=0.0))
    e.action_at(7 * DT)
    e.add(ramp_chunk(8 * DT, 1, base=1.0))
    w1 = np.exp(-0.01)  # ACT's weights, no easing: the newer chunk's 1.0 offset enters at once with its weight
    assert e.action_at(8 * DT).action[0] == pytest.approx(8 * DT / 1e9 + w1 / (1 + w1), abs=1e-6)


def test_config_validation_names_bad_value():
    with pytest.raises(DeployError, match="blend"):
        SchedulerConfig(mode="blend")
    with pytest.raises(DeployError, match="max_chunks"):
        SchedulerConfig(max_chunks=0)
    for bad in (-1, 2.5, True):
        with pytest.raises(DeployError, match="blend_steps must be an int >= 0"):
            SchedulerConfig(blend_steps=bad)


def test_resolve_switch_picks_what_the_policy_supports():
    from dfmp.deploy.scheduler import resolve_switch

    assert resolve_switch(None, supports_prefix=True) is SwitchMode.PREFIX
    assert resolve_switch("auto", supports_prefix=False) is SwitchMode.REPLACE
    assert resolve_switch("ensemble", supports_prefix=False) is SwitchMode.ENSEMBLE
    assert resolve_switch(SwitchMode.PREFIX, supports_prefix=True) is SwitchMode.PREFIX
    # flow can inpaint a prefix (RTC) but deploys with replace unless asked
    assert resolve_switch(None, supports_prefix=True, auto_prefix=False) is SwitchMode.REPLACE
    assert resolve_switch("prefix", supports_prefix=True, auto_prefix=False) is SwitchMode.PREFIX
    with pytest.raises(DeployError, match="the diffusion policy cannot continue a plan.*--switch replace or ensemble"):
        resolve_switch("prefix", supports_prefix=False, policy="diffusion")
    with pytest.raises(DeployError, match=r"unknown switch mode 'blend'; allowed: \['auto', 'replace', 'ensemble', 'prefix'\]"):
        resolve_switch("blend", supports_prefix=True)
