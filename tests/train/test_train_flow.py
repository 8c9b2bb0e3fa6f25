"""Discrete flow matching math, checked against the definitions: the mixture path's marginal,
the Euler step against the CTMC velocity, the sampler with an oracle posterior, the loss minimiser, clamping."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dfmp.train.errors import TrainError
from dfmp.train.policies.dfmp import flow


def binomial_tolerance(p: float, n: int, sigmas: float = 5.0) -> float:
    return sigmas * math.sqrt(max(p * (1 - p), 1e-12) / n) + 1e-9


@settings(max_examples=15, deadline=None, derandomize=True)
@given(t=st.floats(0.0, 1.0), seed=st.integers(0, 2**31 - 1))
def test_path_marginal_is_the_mixture_of_the_endpoints(t, seed):
    n, vocab = 20_000, 7
    g = torch.Generator().manual_seed(seed)
    x0 = torch.randint(vocab, (n, 1), generator=g)
    x1 = (x0 + 1 + torch.randint(vocab - 1, (n, 1), generator=g)) % vocab  # x1 != x0 everywhere
    x_t = flow.sample_path(x0, x1, torch.full((n,), t), generator=g)
    at_x1 = (x_t == x1).float().mean().item()
    at_x0 = (x_t == x0).float().mean().item()
    assert at_x0 + at_x1 == pytest.approx(1.0)  # nothing but the two endpoints
    assert abs(at_x1 - t**2) <= binomial_tolerance(t**2, n)


def test_path_uses_each_rows_own_time():
    n = 4000
    x0, x1 = torch.zeros(2, n, dtype=torch.long), torch.ones(2, n, dtype=torch.long)
    x_t = flow.sample_path(x0, x1, torch.tensor([0.3, 0.9]), generator=torch.Generator().manual_seed(0))
    for row, t in enumerate([0.3, 0.9]):
        assert abs(x_t[row].float().mean().item() - t**2) <= binomial_tolerance(t**2, n)


def posterior_velocity(x: torch.Tensor, posterior: torch.Tensor, t: float) -> torch.Tensor:
    """The marginal CTMC velocity of the module docstring, written out as the reference the sampler's
    step is checked against: u_t(y, x) = 2t / (1 - t^2) [p(y) - delta(y, x)], (B, K, V)."""
    rate = 2 * t / (1 - t * t)
    return rate * (posterior - torch.nn.functional.one_hot(x, posterior.shape[-1]).float())


@pytest.mark.parametrize("t,h", [(0.2, 0.1), (0.5, 0.05), (0.7, 0.1)])
def test_the_euler_step_the_sampler_runs_follows_the_velocity(t, h):
    """P(x_{t+h} = y | x_t) of :func:`flow.euler_step` (the step ``sample_tokens`` runs) is
    delta(y, x_t) + h u_t(y, x_t), u_t the marginal velocity from the posterior; its rows sum to one."""
    n, vocab = 60_000, 4
    g = torch.Generator().manual_seed(1)
    post = torch.tensor([0.1, 0.2, 0.3, 0.4])
    x = torch.full((n, 1), 2, dtype=torch.long)
    out = flow.euler_step(x, post.log().expand(n, 1, vocab), t, h, generator=g)
    expected = torch.nn.functional.one_hot(x[:1, 0], vocab).float()[0] + h * posterior_velocity(x[:1], post[None, None], t)[0, 0]
    assert expected.sum().item() == pytest.approx(1.0) and (expected >= 0).all()
    for y in range(vocab):
        p = expected[y].item()
        assert abs((out == y).float().mean().item() - p) <= binomial_tolerance(p, n), (y, p)


def test_sample_tokens_runs_euler_step(monkeypatch):
    """One step function: the sampler's steps are :func:`flow.euler_step` calls (no second copy)."""
    calls = []
    real = flow.euler_step

    def spy(*args, **kwargs):
        calls.append(args[2])
        return real(*args, **kwargs)

    monkeypatch.setattr(flow, "euler_step", spy)
    x1 = torch.ones(2, 3, dtype=torch.long)
    out = flow.sample_tokens(oracle(x1, 4), torch.zeros(2, 3, dtype=torch.long), 5, torch.Generator().manual_seed(0))
    assert calls == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8]) and torch.equal(out, x1)


def oracle(x1: torch.Tensor, vocab: int, calls: list | None = None):
    def posterior_logits(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        if calls is not None:
            calls.append((x_t.clone(), t.clone()))
        return torch.nn.functional.one_hot(x1, vocab).float() * 1e4

    return posterior_logits


@pytest.mark.parametrize("steps", [1, 2, 10, 25])
@pytest.mark.parametrize("source", ["uniform", "mask"])
def test_sampler_driven_by_an_oracle_posterior_returns_x1(steps, source):
    vocab = 9
    g = torch.Generator().manual_seed(steps)
    x1 = torch.randint(vocab, (16, 12), generator=g)
    x0 = flow.sample_source((16, 12), vocab, source, generator=g)
    calls: list = []
    out = flow.sample_tokens(oracle(x1, vocab, calls), x0, steps=steps, generator=g)
    assert torch.equal(out, x1)
    # The step at t = 0 has zero rate and makes no network call (unless it is the only, last step);
    # the others call it unless no token jumps in them; the last step always does.
    grid = [round(i / steps, 6) for i in range(steps)][1 if steps > 1 else 0 :]
    times = [round(float(t[0]), 6) for _, t in calls]
    assert set(times) <= set(grid) and times == sorted(times) and times[-1] == grid[-1]


def test_a_step_in_which_no_token_jumps_makes_no_network_call_and_keeps_the_distribution():
    """Batch 1, 2 tokens: the early steps (jump probability 2-7 % per token) are mostly skipped, and
    the output still follows the target q1 (the jumps are drawn before, and independently of, the
    posterior)."""
    q1 = torch.tensor([0.5, 0.3, 0.15, 0.05])
    g = torch.Generator().manual_seed(1)
    counts = torch.zeros(4)
    n_calls = 0
    post = true_posterior(q1)

    def counted(x_t, t):
        nonlocal n_calls
        n_calls += 1
        return post(x_t, t)

    n = 3000
    for _ in range(n):
        x0 = flow.sample_source((1, 2), 4, "uniform", generator=g)
        counts += torch.bincount(flow.sample_tokens(counted, x0, steps=10, generator=g).view(-1), minlength=4)
    assert n_calls < 0.75 * 9 * n        # 9 calls per chunk without the skip
    assert 0.5 * (counts / counts.sum() - q1).abs().sum().item() <= 0.04


def true_posterior(q1: torch.Tensor):
    """Exact posterior logits of the mixture path with a uniform source and target q1 (V,), per token."""
    vocab = q1.shape[0]

    def posterior_logits(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        k = (t * t)[:, None, None]
        like = k * torch.nn.functional.one_hot(x_t, vocab).float() + (1 - k) / vocab
        return torch.log(q1 * like)

    return posterior_logits


@pytest.mark.parametrize(("jump", "steps", "tv_max"), [("exact", 10, 0.008), ("exact", 3, 0.008),
                                                       ("euler", 1, 0.008), ("euler", 10, 0.025)])
def test_sampler_with_the_true_posterior_reproduces_the_target(jump, steps, tv_max):
    """Driven by the exact posterior, the sampler's output follows q1: to Monte Carlo noise with the
    exact jump (and with one step), within Euler's O(h) bias (~0.01 at 10 steps) otherwise."""
    n = 100_000
    q1 = torch.tensor([0.5, 0.3, 0.15, 0.05])
    g = torch.Generator().manual_seed(0)
    x0 = flow.sample_source((n, 1), 4, "uniform", generator=g)
    out = flow.sample_tokens(true_posterior(q1), x0, steps=steps, generator=g, jump=jump)
    empirical = torch.bincount(out.view(-1), minlength=4).float() / n
    assert 0.5 * (empirical - q1).abs().sum().item() <= tv_max, empirical


def test_exact_jump_probabilities_compose_to_the_scheduler():
    """Not arriving in any of the steps from 0 to t has probability 1 - kappa(t)."""
    h = 0.1
    stay = 1.0
    for i in range(7):
        stay *= 1 - flow.jump_probability(i * h, h, "exact")
    assert stay == pytest.approx(1 - 0.7**2)


@pytest.mark.parametrize("t", [0.1, 0.5, 0.8])
def test_one_euler_step_jumps_with_probability_h_times_the_rate(t):
    n, vocab, h = 40_000, 5, 0.1
    g = torch.Generator().manual_seed(0)
    x = torch.zeros(n, 1, dtype=torch.long)
    x1 = torch.ones(n, 1, dtype=torch.long)
    out = flow.euler_step(x, oracle(x1, vocab)(x, torch.full((n,), t)), t, h, generator=g)
    p = h * 2 * t / (1 - t * t)
    assert set(out.unique().tolist()) <= {0, 1}
    assert abs(out.float().mean().item() - p) <= binomial_tolerance(p, n)


def exact_expected_loss(logits: torch.Tensor, q1: torch.Tensor, t: float, kind: str, source: str) -> torch.Tensor:
    """E over x1 ~ q1 and x_t ~ path of the per-token loss, by enumeration (V states, one token).

    logits: (S, V), the prediction for each value of x_t (S = V, or V + 1 with the mask token).
    """
    vocab = q1.shape[0]
    states = vocab + (source == "mask")
    total = logits.new_zeros(())
    for y in range(vocab):  # x1
        for x in range(states):  # x_t
            if source == "uniform":
                p_x = t * t * (x == y) + (1 - t * t) / vocab
            else:
                p_x = t * t * (x == y) + (1 - t * t) * (x == vocab)
            if p_x == 0:
                continue
            weight = q1[y] * p_x
            loss = flow.flow_loss(logits[x].view(1, 1, -1), torch.tensor([[y]]), torch.tensor([[x]]), torch.tensor([t]), kind)
            total = total + weight * loss
    return total


def true_posterior_logits(q1: torch.Tensor, t: float, source: str) -> torch.Tensor:
    vocab = q1.shape[0]
    states = vocab + (source == "mask")
    rows = []
    for x in range(states):
        if source == "uniform":
            like = t * t * (torch.arange(vocab) == x).float() + (1 - t * t) / vocab
        else:
            like = t * t * (torch.arange(vocab) == x).float() + (1 - t * t) * float(x == vocab)
        post = q1 * like
        rows.append(torch.log(post / post.sum() + 1e-30))
    return torch.stack(rows)


@settings(max_examples=8, deadline=None, derandomize=True)
@given(
    t=st.floats(0.05, 0.95),
    seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["kl", "ce"]),
    source=st.sampled_from(["uniform", "mask"]),
)
def test_loss_is_smallest_at_the_true_posterior(t, seed, kind, source):
    vocab = 4
    g = torch.Generator().manual_seed(seed)
    q1 = torch.softmax(torch.randn(vocab, generator=g) * 1.5, 0)
    best = true_posterior_logits(q1, t, source).requires_grad_(True)
    at_best = exact_expected_loss(best, q1, t, kind, source)
    (grad,) = torch.autograd.grad(at_best, best)
    assert grad.abs().max() < 1e-4  # a stationary point ...
    for _ in range(5):  # ... and a minimum
        other = best.detach() + torch.randn(best.shape, generator=g)
        assert exact_expected_loss(other, q1, t, kind, source) > at_best.detach() - 1e-6


def test_generalized_kl_is_zero_when_the_posterior_is_exact_and_the_token_arrived():
    logits = torch.tensor([[[20.0, -20.0, -20.0]]])
    x1 = torch.tensor([[0]])
    assert flow.generalized_kl_loss(logits, x1, x1, torch.tensor([0.5])).abs().item() < 1e-6


def test_prefix_clamping_keeps_clamped_tokens_at_every_step():
    vocab, b, k = 6, 8, 10
    g = torch.Generator().manual_seed(3)
    tokens = torch.randint(vocab, (b, k), generator=g)
    mask = torch.rand(b, k, generator=g) < 0.4
    calls: list = []

    def noisy(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        calls.append(x_t.clone())
        return torch.randn(b, k, vocab, generator=g)

    x0 = flow.sample_source((b, k), vocab, "mask")
    out = flow.sample_tokens(noisy, x0, steps=10, generator=g, prefix=(tokens, mask))
    for x in [*calls, out]:
        assert torch.equal(x[mask], tokens[mask])
    assert (out[~mask] < vocab).all()


def test_sample_time_lies_in_zero_to_one_minus_eps():
    t = flow.sample_time(50_000, eps=0.1, generator=torch.Generator().manual_seed(0))
    assert t.min() >= 0 and t.max() < 0.9 and t.max() > 0.89


def test_bad_arguments_are_refused():
    with pytest.raises(TrainError, match="allowed: kl, ce"):
        flow.flow_loss(torch.zeros(1, 1, 2), torch.zeros(1, 1, dtype=torch.long), torch.zeros(1, 1, dtype=torch.long),
                       torch.zeros(1), "mse")
    with pytest.raises(TrainError, match="allowed: uniform, mask"):
        flow.sample_source((1, 2), 4, "gauss")
    with pytest.raises(TrainError, match="steps must be >= 1"):
        flow.sample_tokens(oracle(torch.zeros(1, 2, dtype=torch.long), 4), torch.zeros(1, 2, dtype=torch.long), steps=0)
    with pytest.raises(TrainError, match="prefix"):
        flow.clamp_prefix(torch.zeros(2, 3, dtype=torch.long), (torch.zeros(2, 4, dtype=torch.long), torch.ones(2, 3)))
    with pytest.raises(TrainError, match="allowed: euler, exact"):
        flow.sample_tokens(oracle(torch.zeros(1, 2, dtype=torch.long), 4), torch.zeros(1, 2, dtype=torch.long), jump="rk4")
    with pytest.raises(TrainError, match="eps"):
        flow.sample_time(4, eps=1.5)


def test_temperature_zero_and_last_argmax_take_the_posterior_mode():
    """Greedy sampling returns the posterior's mode whatever the seed; a temperature below 1 sharpens draws."""
    V, K = 6, 5
    probs = torch.tensor([0.05, 0.1, 0.5, 0.15, 0.1, 0.1])
    logits = probs.log().expand(1, K, V)
    x0 = torch.zeros(1, K, dtype=torch.long)
    for seed in range(3):
        g = torch.Generator().manual_seed(seed)
        greedy = flow.sample_tokens(lambda x, t: logits, x0, steps=4, generator=g, temperature=0.0)
        assert greedy.tolist() == [[2] * K]
        g = torch.Generator().manual_seed(seed)
        last = flow.euler_step(x0, logits, 0.9, 0.1, g, last=True, last_argmax=True)
        assert last.tolist() == [[2] * K]
    g = torch.Generator().manual_seed(0)
    many = torch.zeros(4000, K, dtype=torch.long)
    cold = flow.euler_step(many, probs.log().expand(4000, K, V), 0.9, 0.1, g, last=True, temperature=0.5)
    hot = flow.euler_step(many, probs.log().expand(4000, K, V), 0.9, 0.1, g, last=True, temperature=1.0)
    # p^(1/T) renormalised: the mode's share rises from 0.5 to 0.25 / (0.25 + 0.0025 + 0.01 + 0.0225 + 0.01 + 0.01)
    assert abs((hot == 2).float().mean().item() - 0.5) < 0.02
    assert abs((cold == 2).float().mean().item() - 0.25 / 0.305) < 0.02
    with pytest.raises(TrainError, match="temperature must be >= 0"):
        flow.euler_step(x0, logits, 0.5, 0.1, temperature=-1.0)


@pytest.mark.parametrize("steps", [1, 3, 10])
def test_confident_unmasking_follows_the_schedule_and_never_changes_a_kept_token(steps):
    """With an oracle posterior it returns x1; after step i exactly round(F t_{i+1}^2) free tokens are unmasked,
    a kept token never changes, and a step that unmasks nothing asks the network for nothing."""
    vocab, shape = 9, (6, 20)
    g = torch.Generator().manual_seed(steps)
    x1 = torch.randint(vocab, shape, generator=g)
    seen: list[torch.Tensor] = []

    def posterior(x, t):
        seen.append(x.clone())
        return torch.nn.functional.one_hot(x1, vocab).float() * 50.0

    out = flow.sample_tokens_confident(posterior, vocab, shape, steps, generator=g)
    assert torch.equal(out, x1)
    target = flow.unmask_schedule(torch.ones(shape, dtype=torch.bool), steps)
    assert target[-1].tolist() == [20] * 6
    before = [0] + target[:-1, 0].tolist()  # unmasked tokens when step i starts
    calls = [before[i] for i in range(steps) if target[i, 0] > before[i]]  # only steps that unmask something call
    assert [int((x[0] != vocab).sum()) for x in seen] == calls
    for a, b in zip(seen, seen[1:], strict=False):
        kept = a != vocab
        assert torch.equal(b[kept], a[kept])


def _sharp_and_flat(vocab: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Every other of ``k`` positions sharp (one bin at p = 1), the rest flat (p = 1 / vocab for every bin):
    (sharp (k,) bool, logits (1, k, vocab))."""
    sharp = torch.zeros(k, dtype=torch.bool)
    sharp[::2] = True
    logits = torch.where(sharp[:, None], torch.nn.functional.one_hot(torch.arange(k) % vocab, vocab) * 20.0,
                         torch.zeros(k, vocab))[None]
    return sharp, logits


def _recording(logits: torch.Tensor, seen: list[torch.Tensor]):
    """A posterior that returns ``logits`` for any input and appends each x_t it is asked about to ``seen``."""

    def posterior(x, t):
        seen.append(x.clone())
        return logits.expand(x.shape[0], -1, -1)

    return posterior


def test_confident_unmasking_keeps_the_surer_draws_first_and_the_prefix():
    """Draws are kept in proportion to their probability: with 5 sharp tokens (p = 1) and 5 flat ones (p = 1/8
    for any draw), the 2 tokens unmasked in the first step are sharp ones 5 / (5 + 5/8) = 89 % of the time each
    (random order: 50 %), and a flat one still gets chosen sometimes (the greedy order never would). Prefix
    tokens are never redrawn."""
    vocab, k, rows = 8, 10, 1000
    sharp, logits = _sharp_and_flat(vocab, k)
    first: list[torch.Tensor] = []
    posterior = _recording(logits, first)
    flow.sample_tokens_confident(posterior, vocab, (rows, k), steps=2, generator=torch.Generator().manual_seed(0))
    after_first = first[1] != vocab  # round(10 * 0.5^2) = 2 unmasked after the first step
    assert (after_first.sum(-1) == 2).all()
    share = float(after_first[:, sharp].sum()) / (2 * rows)
    assert 0.8 < share < 0.97, share
    known = torch.zeros(1, k, dtype=torch.bool)
    known[0, :3] = True
    tokens = torch.full((1, k), 7)
    out = flow.sample_tokens_confident(posterior, vocab, (1, k), 4, prefix=(tokens, known))
    assert out[0, :3].tolist() == [7, 7, 7] and int(out.max()) < vocab


def test_annealed_choice_gets_greedier_step_by_step():
    """``choice_anneal`` scales step i's choice noise by 1 - i / steps: the first step chooses in proportion to
    probability exactly as without it (same draws), a later one prefers the sure tokens more strongly. 5 sharp and
    5 flat tokens, 4 steps (unmasked after each: 1, 2, 6, 10): the share of sharp tokens among the ones the third
    step (noise x 0.5) keeps is higher with annealing, over 2000 rows."""
    vocab, k, rows = 8, 10, 2000
    sharp, logits = _sharp_and_flat(vocab, k)

    def shares(anneal: bool) -> tuple[float, float]:
        seen: list[torch.Tensor] = []
        flow.sample_tokens_confident(_recording(logits, seen), vocab, (rows, k), steps=4, generator=torch.Generator().manual_seed(0),
                                     choice_anneal=anneal)
        first = seen[1] != vocab
        third = (seen[3] != vocab) & (seen[2] == vocab)
        return float(first[:, sharp].sum()) / float(first.sum()), float(third[:, sharp].sum()) / float(third.sum())

    plain, annealed = shares(False), shares(True)
    assert plain[0] == annealed[0]  # step 0: noise x 1 either way, the same draws
    assert annealed[1] > plain[1] + 0.03, (plain, annealed)


@pytest.mark.parametrize("sampler", ["confident", "euler"])
def test_the_sampler_records_the_logits_each_token_was_drawn_from(sampler):
    """``record`` ends with, for every free token, the logits of the step that gave it its final value (the
    posterior changes from step to step here, so a row from another step would not match); prefix rows stay NaN,
    and the draws are the same as without ``record``."""
    vocab, shape = 6, (4, 12)
    known = torch.zeros(shape, dtype=torch.bool)
    known[:, :3] = True
    prefix = (torch.full(shape, 2), known)
    steps_logits: list[torch.Tensor] = []
    inputs: list[torch.Tensor] = []

    def posterior(x, t):
        inputs.append(x.clone())
        g = torch.Generator().manual_seed(int(1000 * float(t[0])))
        steps_logits.append(torch.randn(*shape, vocab, generator=g))
        return steps_logits[-1]

    def run(record):
        g = torch.Generator().manual_seed(0)
        if sampler == "confident":
            return flow.sample_tokens_confident(posterior, vocab, shape, 5, g, prefix, record=record)
        return flow.sample_tokens(posterior, torch.randint(vocab, shape, generator=torch.Generator().manual_seed(1)),
                                  5, g, prefix, record=record)

    plain = run(None)
    steps_logits.clear()
    inputs.clear()
    record = torch.full((*shape, vocab), float("nan"))
    out = run(record)
    assert torch.equal(out, plain)
    assert record[known].isnan().all() and not record[~known].isnan().any()
    matches = torch.stack([(record == lg).all(-1) for lg in steps_logits])  # (calls, B, K)
    assert (matches.sum(0)[~known] >= 1).all()
    if sampler == "confident":  # a token keeps the row of the step that unmasked it: the first call after which it is set
        seen = [*inputs, out]
        for i, lg in enumerate(steps_logits):
            new_here = (seen[i] == vocab) & (seen[i + 1] != vocab)
            assert new_here.any() and (record[new_here] == lg[new_here]).all()


def test_the_equal_grid_unmasks_the_same_number_of_tokens_every_step_at_the_time_it_names():
    """``grid="equal"``: t_i = sqrt(i / n), so kappa(t_i) = i / n: every step unmasks F / n tokens (the uniform grid
    unmasks 7, 21, 35, 49 of 112 in 4 steps), and each network call is told the t whose unmasked share it sees."""
    free = torch.ones(1, 112, dtype=torch.bool)
    assert torch.diff(flow.unmask_schedule(free, 4)[:, 0], prepend=torch.zeros(1, dtype=torch.long)).tolist() == [7, 21, 35, 49]
    assert torch.diff(flow.unmask_schedule(free, 4, "equal")[:, 0], prepend=torch.zeros(1, dtype=torch.long)).tolist() == [28] * 4
    torch.testing.assert_close(flow.kappa(flow.unmask_times(4, "equal")), torch.arange(5, dtype=torch.float64) / 4)
    vocab, shape = 9, (2, 112)
    x1 = torch.randint(vocab, shape, generator=torch.Generator().manual_seed(0))
    calls: list[tuple[float, float]] = []

    def posterior(x, t):
        calls.append((float(t[0]), float((x != vocab).float().mean())))
        return torch.nn.functional.one_hot(x1, vocab).float() * 50.0

    out = flow.sample_tokens_confident(posterior, vocab, shape, 4, generator=torch.Generator().manual_seed(1), grid="equal")
    assert torch.equal(out, x1)
    for t, share in calls:
        assert abs(flow.kappa(torch.tensor(t)).item() - share) < 1 / 112
    assert [round(t, 3) for t, _ in calls] == [0.0, 0.5, 0.707, 0.866]
    with pytest.raises(TrainError, match="unmask grid must be one of"):
        flow.unmask_times(4, "cosine")


@pytest.mark.parametrize("sampler", ["euler", "confidence"])
def test_min_p_leaves_out_the_tail_and_keeps_two_comparable_modes_at_their_ratio(sampler):
    """min_p = 0.1: values under a tenth of the row's most probable one are never drawn; the rest keep their ratios
    (one draw; the confidence sampler's own choice of which draws to keep favours the likelier values a little)."""
    V, K, n = 6, 4, 3000
    probs = torch.tensor([0.40, 0.01, 0.03, 0.30, 0.26, 0.0])  # 0.03 / 0.40 < 0.1 <= 0.26 / 0.40
    logits = probs.clamp_min(1e-12).log().expand(n, K, V)
    g = torch.Generator().manual_seed(0)
    if sampler == "euler":
        out = flow.euler_step(torch.zeros(n, K, dtype=torch.long), logits, 0.9, 0.1, g, last=True, min_p=0.1)
        full = flow.euler_step(torch.zeros(n, K, dtype=torch.long), logits, 0.9, 0.1, g, last=True)
    else:
        out = flow.sample_tokens_confident(lambda x, t: logits, V, (n, K), steps=3, generator=g, min_p=0.1)
        full = flow.sample_tokens_confident(lambda x, t: logits, V, (n, K), steps=3, generator=g)
    share = torch.bincount(out.flatten(), minlength=V).float() / out.numel()
    assert share[1] == 0 and share[2] == 0 and share[5] == 0
    kept = probs[[0, 3, 4]] / probs[[0, 3, 4]].sum()
    assert torch.allclose(share[[0, 3, 4]], kept, atol=0.02 if sampler == "euler" else 0.04)
    assert (full == 2).float().mean() > 0.01  # without it the tail is drawn (3 % of one draw)
    with pytest.raises(TrainError, match=r"min_p must lie in \[0, 1\)"):
        flow.euler_step(torch.zeros(1, K, dtype=torch.long), logits[:1], 0.5, 0.1, min_p=1.0)
    with pytest.raises(TrainError, match=r"min_p must lie in \[0, 1\)"):
        flow.sample_tokens_confident(lambda x, t: logits[:1], V, (1, K), min_p=float("nan"))


def test_peak_order_keeps_the_weights_of_two_modes_where_the_draw_order_favours_the_majority():
    """A chunk of K = 8 tokens that is all 0 (30 %) or all 1 (70 %), as a consistent posterior gives it: once a token
    is kept the others follow it, before that each is 0 w.p. 0.3. The first step keeps one token. Ordered by the drawn
    value's probability, the 1s drawn (p 0.7) are kept before the 0s (p 0.3): all-0 chunks come out ~16 % of the time
    (0.3·0.3 / (0.3·0.3 + 0.7·0.7)); ordered by each position's peak (0.7 everywhere, independent of the draw), the
    kept token is an exact draw and all-0 chunks keep their 30 %. 4000 chunks: binomial sd 0.7 points."""
    vocab, k, rows = 2, 8, 4000
    prior = torch.log(torch.tensor([0.3, 0.7]))

    def posterior(x, t):
        kept = x != vocab
        first = torch.where(kept.any(-1), torch.where(kept, x, vocab).amin(-1), -1)  # the value kept, -1 if none
        logits = prior.expand(x.shape[0], k, vocab).clone()
        follow = first >= 0
        logits[follow] = torch.nn.functional.one_hot(first[follow], vocab).float()[:, None, :].expand(-1, k, -1) * 30.0
        return logits

    def zeros_share(order: str) -> float:
        out = flow.sample_tokens_confident(posterior, vocab, (rows, k), steps=3, order=order,
                                           generator=torch.Generator().manual_seed(0))
        assert ((out == out[:, :1]).all(-1)).all()  # every chunk follows one mode
        return float((out[:, 0] == 0).float().mean())

    assert 0.27 < zeros_share("peak") < 0.33
    assert zeros_share("draw") < 0.20
    with pytest.raises(TrainError, match="order must be one of"):
        flow.sample_tokens_confident(posterior, vocab, (1, k), order="value")


@pytest.mark.parametrize("tau, lo, hi", [(0.0, 1.0, 1.0), (1.0, 0.8, 0.97), (50.0, 0.42, 0.58)])
def test_the_choice_temperature_moves_the_first_choice_from_greedy_to_random(tau, lo, hi):
    """The 5 sharp / 5 flat tokens of the test above: the first step keeps sharp ones always at choice temperature 0
    (greedy), 89 % of the time at 1, and about half the time (the random order's share) at 50."""
    vocab, k, rows = 8, 10, 1000
    sharp, logits = _sharp_and_flat(vocab, k)
    seen: list[torch.Tensor] = []
    flow.sample_tokens_confident(_recording(logits, seen), vocab, (rows, k), steps=2,
                                 generator=torch.Generator().manual_seed(0), choice_temperature=tau)
    share = float((seen[1] != vocab)[:, sharp].sum()) / (2 * rows)
    assert lo <= share <= hi, share
