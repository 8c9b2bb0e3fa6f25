"""The DFMP policy: loss and gradients, seeded sampling, prefix inpainting, safetensors round trip,
config errors, and a tiny CPU training run that must find both modes of a bimodal target."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from dfmp.train.errors import TrainError
from dfmp.train.policies import make_policy
from dfmp.train.policies.base import PolicyShapes
from dfmp.train.policies.dfmp.policy import consensus_mean

SMALL_UNET = {"down_dims": [16, 32], "kernel_size": 3, "n_groups": 4, "step_embed_dim": 16}


def small_policy(tokenizer: str = "bin", vocab: int = 16, action_dim: int = 2, horizon: int = 8, **config):
    shapes = PolicyShapes(obs_dim=2, action_dim=action_dim, T_o=1, T_p=horizon, T_a=4)
    options = {"steps": 40, "batch_size": 64} if "vq" in tokenizer else {}
    cfg = {"tokenizer": tokenizer, "vocab_size": vocab, "tokenizer_options": options, "embed_dim": 16,
           "unet": SMALL_UNET, **config}
    return make_policy("dfmp", shapes, cfg)


def chunks(n: int, horizon: int = 8, dim: int = 2, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, horizon)[None, :, None]
    return np.clip(np.sin(2 * np.pi * t + rng.uniform(0, 6.3, (n, 1, dim))) * 0.9, -1, 1).astype(np.float32)


@pytest.mark.parametrize(("tokenizer", "loss", "source"), [("bin", "kl", "uniform"), ("chunkvq", "ce", "mask"),
                                                           ("kdtree", "kl", "mask")])
def test_loss_trains_the_network_but_not_the_tokenizer(tokenizer, loss, source):
    policy = small_policy(tokenizer, loss=loss, source=source)
    data = chunks(64)
    policy.fit(data)
    obs = {"state": torch.randn(8, 1, 2)}
    value = policy.compute_loss(obs, torch.from_numpy(data[:8]))
    assert value.ndim == 0 and torch.isfinite(value)
    value.backward()
    assert policy.embed.weight.grad is not None and policy.embed.weight.grad.abs().sum() > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.net.parameters())
    assert all(p.grad is None for p in policy.tokenizer.parameters())


@pytest.mark.parametrize("jump", ["euler", "exact"])
def test_sampling_is_seeded_and_has_the_chunk_shape(jump):
    policy = small_policy(jump=jump).eval()
    policy.fit(chunks(64))
    obs = {"state": torch.randn(3, 1, 2)}
    a = policy.predict_normalized(obs, generator=torch.Generator().manual_seed(7))
    b = policy.predict_normalized(obs, generator=torch.Generator().manual_seed(7))
    assert a.shape == (3, 8, 2) and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert a.abs().max() <= 1.0 + 1e-6


@pytest.mark.parametrize("tokenizer", ["bin", "kdtree", "chunkvq"])
def test_prefix_keeps_the_known_steps(tokenizer):
    policy = small_policy(tokenizer).eval()
    data = chunks(64)
    policy.fit(data)
    previous = torch.from_numpy(data[:4])
    tokens, mask = policy.prefix_from_actions(previous, known_steps=3)
    cond = policy.obs_encoder({"state": torch.randn(4, 1, 2)})
    out = policy.sample_tokens(cond, torch.Generator().manual_seed(0), steps=5, prefix=(tokens, mask))
    assert torch.equal(out[mask], tokens[mask])
    if tokenizer == "chunkvq":
        assert not mask.any()  # a whole-chunk token is never clamped
    else:
        clamped = policy.tokenizer.decode(out)[:, :3]
        assert torch.allclose(clamped, policy.tokenizer.decode(tokens)[:, :3])
        assert int(mask.sum()) == 4 * 3 * (2 if tokenizer == "bin" else 1)


def test_consensus_mean_stays_in_the_majority_mode_and_averages_its_noise():
    rng = torch.Generator().manual_seed(0)
    mode_a = 0.5 + 0.05 * torch.randn(5, 8, 2, generator=rng)     # 5 noisy chunks around +0.5
    mode_b = -0.5 + 0.05 * torch.randn(3, 8, 2, generator=rng)    # 3 around -0.5
    chunks_ = torch.cat([mode_b[:1], mode_a, mode_b[1:]])[None]  # (1, 8, 8, 2), modes interleaved
    out = consensus_mean(chunks_, keep=4)
    assert out.shape == (1, 8, 2)
    assert (out - 0.5).abs().max() < 0.1                         # not the two-mode mean (~0.125)
    assert (out - 0.5).std() < mode_a.std()                      # less noise than one draw
    with pytest.raises(TrainError, match="consensus must be in"):
        consensus_mean(chunks_, keep=9)


def test_samples_draws_several_chunks_per_observation_and_keeps_the_prefix():
    policy = small_policy(samples=6, consensus=3, decode_smooth=0.0).eval()   # the clamped rows as clamped
    data = chunks(64)
    policy.fit(data)
    obs = {"state": torch.randn(2, 1, 2)}
    a = policy.predict_normalized(obs, generator=torch.Generator().manual_seed(1))
    b = policy.predict_normalized(obs, generator=torch.Generator().manual_seed(1))
    assert a.shape == (2, 8, 2) and torch.equal(a, b)
    tokens, mask = policy.prefix_from_actions(torch.from_numpy(data[:2]), known_steps=3)
    cond = policy.obs_encoder(obs)
    out = policy.sample(cond, torch.Generator().manual_seed(0), prefix=(tokens, mask))
    assert torch.allclose(out[:, :3], policy.tokenizer.decode(tokens)[:, :3])
    with pytest.raises(TrainError, match="samples >= 1 and 0 <= consensus <= samples"):
        small_policy(samples=2, consensus=3)


def test_checkpoint_round_trip_through_safetensors(tmp_path):
    policy = small_policy("quantile", source="mask").eval()
    policy.fit(chunks(64))
    path = tmp_path / "model.safetensors"
    save_file({k: v.contiguous() for k, v in policy.state_dict().items()}, str(path))
    shapes = policy.shapes
    fresh = make_policy("dfmp", shapes, policy.checkpoint_config()).eval()
    fresh.load_state_dict(load_file(str(path)))
    obs = {"state": torch.randn(2, 1, 2)}
    a = policy.predict_normalized(obs, generator=torch.Generator().manual_seed(1))
    b = fresh.predict_normalized(obs, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)


def test_bf16_inference_cast_samples_with_a_float32_tokenizer():
    from dfmp.train.networks.unet1d import cast_conv_weights

    policy = small_policy("chunkperdimvq").eval()
    policy.fit(chunks(64))
    cast_conv_weights(policy, torch.bfloat16)  # what InferencePolicy.load(dtype="bf16") does
    assert policy.net.final[0][0].weight.dtype == torch.bfloat16 and policy.net.final[1].weight.dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in policy.tokenizer.parameters())
    out = policy.predict_normalized({"state": torch.randn(2, 1, 2)}, generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, 8, 2) and out.dtype == torch.float32 and torch.isfinite(out).all()


def test_config_errors_name_the_bad_value():
    with pytest.raises(TrainError, match="unknown dfmp config keys \\['vocabulary'\\]"):
        small_policy(vocabulary=3)
    with pytest.raises(TrainError, match=r"unmask_grid is one of \('uniform', 'equal'\), got 'cosine'"):
        small_policy(unmask_grid="cosine")
    with pytest.raises(TrainError, match=r"min_p is a fraction in \[0, 1\) of a draw's most probable value, got -0.1"):
        small_policy(min_p=-0.1)
    with pytest.raises(TrainError, match="loss must be one of"):
        small_policy(loss="mse")
    with pytest.raises(TrainError, match="source must be one of"):
        small_policy(source="gauss")
    with pytest.raises(TrainError, match="jump must be one of"):
        small_policy(jump="rk4")
    with pytest.raises(TrainError, match="flow_steps"):
        small_policy(flow_steps=0)
    policy = small_policy()
    with pytest.raises(TrainError, match="before encode"):  # TokenizerError is a TrainError
        policy.compute_loss({"state": torch.zeros(1, 1, 2)}, torch.zeros(1, 8, 2))


def test_label_sigma_smooths_the_ce_labels_and_is_refused_where_it_means_nothing():
    data = torch.from_numpy(chunks(16))
    obs = {"state": torch.randn(16, 1, 2)}
    hard, soft = small_policy(loss="ce"), small_policy(loss="ce", label_sigma=1.0)
    soft.load_state_dict(hard.state_dict())
    for p in (hard, soft):
        p.fit(data.numpy())
    torch.manual_seed(0)
    l_hard = hard.compute_loss(obs, data)
    torch.manual_seed(0)
    l_soft = soft.compute_loss(obs, data)
    assert torch.isfinite(l_soft) and not torch.isclose(l_hard, l_soft)  # same draws, other labels
    with pytest.raises(TrainError, match="needs loss 'ce' and an ordinal tokenizer"):
        small_policy(loss="kl", label_sigma=1.0)
    with pytest.raises(TrainError, match="needs loss 'ce' and an ordinal tokenizer"):
        small_policy("kdtree", loss="ce", label_sigma=1.0)
    with pytest.raises(TrainError, match="label_sigma"):
        small_policy(loss="ce", label_sigma=-1.0)


def test_token_layout_resolves_per_tokenizer_and_refuses_step_for_chunk_tokens():
    expected = {"bin": ("step", 2), "quantile": ("step", 2), "perdimvq": ("step", 2), "kdtree": ("step", 1),
                "vqvae": ("step", 1), "chunkvq": ("sequence", 1), "chunkperdimvq": ("sequence", 1)}
    for name, (layout, groups) in expected.items():
        policy = small_policy(name)
        assert (policy.layout, policy.groups) == (layout, groups), name
    assert small_policy("bin", token_layout="sequence").layout == "sequence"
    with pytest.raises(TrainError, match="token_layout 'step' needs tokens grouped per time step"):
        small_policy("chunkperdimvq", token_layout="step")
    with pytest.raises(TrainError, match="token_layout must be one of"):
        small_policy(token_layout="grid")


@pytest.mark.parametrize("layout", ["step", "sequence"])
def test_logits_have_one_row_per_token(layout):
    policy = small_policy("bin", token_layout=layout)
    policy.fit(chunks(32))
    x_t = torch.randint(16, (3, policy.num_tokens))
    logits = policy.posterior_logits(x_t, torch.rand(3), policy.obs_encoder({"state": torch.zeros(3, 1, 2)}))
    assert logits.shape == (3, 16, 16)  # K = T_p * D_a = 16 tokens, V = 16


def test_a_tiny_dfmp_finds_both_modes_of_a_bimodal_target():
    """One observation, two equally likely chunks, (+0.6, -0.6) or (-0.6, +0.6) at every step: a
    trained DFMP (bin tokens, step layout, the default mask source) must produce both (each >= 30% of 200
    samples) with the two dimensions matched, and few chunks anywhere else, when it unmasks in random order
    (the CTMC's own jumps). Confidence-ordered unmasking (the default sampler) keeps both too, but favours the
    mode the network rates higher: each unmasking step keeps draws in proportion to their probability, so the
    first tokens lean to the likelier mode and the rest follow them (measured 44 / 55 and, with another thread
    count in training, 30 / 70, where random order gave 48 / 48; without the Gumbel noise on the confidence,
    MaskGIT's greedy order, 0 / 98)."""
    policy = _train_bimodal()
    shares = {u: _mode_shares(policy, u) for u in ("random", "confidence")}
    first, second = shares["random"]
    assert first >= 0.3 and second >= 0.3, shares
    assert 1 - first - second <= 0.15, shares
    first, second = shares["confidence"]
    assert first >= 0.2 and second >= 0.2 and 1 - first - second <= 0.15, shares


def _train_bimodal():
    torch.manual_seed(0)
    shapes = PolicyShapes(obs_dim=1, action_dim=2, T_o=1, T_p=4, T_a=2)
    policy = make_policy("dfmp", shapes, {"tokenizer": "bin", "vocab_size": 8, "embed_dim": 16,
                                          "unet": {"down_dims": [16, 32], "kernel_size": 3, "n_groups": 8,
                                                   "step_embed_dim": 32}})
    rng = np.random.default_rng(0)
    sign = np.where(rng.random(512) < 0.5, 1.0, -1.0)
    data = np.stack([0.6 * sign, -0.6 * sign], -1)[:, None, :].repeat(4, 1) + rng.normal(0, 0.02, (512, 4, 2))
    data = np.clip(data, -1, 1).astype(np.float32)
    # The bins span [-1, 1]: fit on the data plus the two extreme chunks.
    policy.fit(np.concatenate([data, -np.ones((1, 4, 2)), np.ones((1, 4, 2))]).astype(np.float32))
    opt = torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=3e-3)
    actions = torch.from_numpy(data)
    obs = {"state": torch.zeros(64, 1, 1)}
    g = torch.Generator().manual_seed(0)
    for _ in range(250):
        batch = actions[torch.randint(len(actions), (64,), generator=g)]
        loss = policy.compute_loss(obs, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return policy.eval()


def _mode_shares(policy, unmask: str) -> tuple[float, float]:
    policy.config["unmask"] = unmask
    out = policy.predict_normalized({"state": torch.zeros(200, 1, 1)}, generator=torch.Generator().manual_seed(1))
    mean = out.mean(dim=1)  # (200, D_a)
    first = ((mean[:, 0] > 0.4) & (mean[:, 1] < -0.4)).float().mean().item()
    second = ((mean[:, 0] < -0.4) & (mean[:, 1] > 0.4)).float().mean().item()
    return first, second


def test_sampling_folds_the_embedding_into_the_first_layer_without_changing_the_result(monkeypatch):
    from dfmp.train.policies.dfmp.policy import DFMPPolicy

    policy = small_policy("bin", temperature=0.5).eval()
    policy.fit(chunks(32))
    cond = policy.obs_encoder({"state": torch.randn(4, 1, 2)})
    x_t, t = torch.randint(16, (4, policy.num_tokens)), torch.rand(4)
    table = policy.input_table()
    assert table is not None
    torch.testing.assert_close(policy.posterior_logits(x_t, t, cond, table), policy.posterior_logits(x_t, t, cond),
                               atol=1e-5, rtol=1e-5)
    fast = policy.sample_tokens(cond, torch.Generator().manual_seed(3))
    monkeypatch.setattr(DFMPPolicy, "input_table", lambda self: None)  # the embedding, then the U-Net
    assert torch.equal(policy.sample_tokens(cond, torch.Generator().manual_seed(3)), fast)
    monkeypatch.undo()
    assert small_policy("bin", token_layout="sequence").input_table() is None  # position embedding: no table


def test_training_through_the_input_table_gives_the_gradients_of_the_embedding_path(monkeypatch):
    from dfmp.train.policies.dfmp.policy import DFMPPolicy

    def loss_and_grads(policy) -> tuple[torch.Tensor, list[torch.Tensor]]:
        policy.zero_grad()
        torch.manual_seed(5)  # the same t, source and path draws both times
        loss = policy.loss(cond, torch.from_numpy(chunks(4)))
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in policy.parameters() if p.grad is not None]

    policy = small_policy("bin", loss="ce", label_sigma=1.0).train()
    policy.fit(chunks(32))
    cond = torch.randn(4, policy.cond_dim)
    calls = []
    table_of = DFMPPolicy.input_table
    monkeypatch.setattr(DFMPPolicy, "input_table", lambda self: calls.append(1) or table_of(self))
    fast, fast_grads = loss_and_grads(policy)
    assert calls and policy.embed.weight.grad is not None and policy.embed.weight.grad.abs().sum() > 0
    monkeypatch.setattr(DFMPPolicy, "input_table", lambda self: None)  # the embedding, then the first convolution
    slow, slow_grads = loss_and_grads(policy)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)
    assert len(fast_grads) == len(slow_grads)
    for a, b in zip(fast_grads, slow_grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_the_input_table_is_kept_at_inference_until_the_weights_change():
    policy = small_policy("bin").eval()
    policy.fit(chunks(32))
    with torch.no_grad():
        table = policy.input_table()
        assert policy.input_table() is table  # kept across chunks
        policy.embed.weight.add_(0.1)  # an optimizer step
        moved = policy.input_table()
    assert moved is not table and not torch.allclose(moved.rows, table.rows)
    torch.testing.assert_close(moved.rows, policy.input_table().rows)  # autograd on: computed afresh, the same
    assert policy.input_table() is not policy.input_table()


def loss_with_spoiled_logits(monkeypatch, policy, cond, data, where) -> tuple[tuple[float, float], torch.Tensor]:
    """``policy.loss`` twice on the same draws, as computed and with the logits at ``where(x_t)`` (B, K) bool turned
    against their own values; returns the two losses and the x_t the network saw."""
    real, seen, losses = policy.posterior_logits, {}, []

    def spy(x_t, t, cond, table=None, spoil=False):
        seen["x_t"] = x_t
        logits = real(x_t, t, cond, table)
        return torch.where(where(x_t)[..., None], -logits * 100, logits) if spoil else logits

    for spoil in (False, True):
        monkeypatch.setattr(policy, "posterior_logits", lambda *a, spoil=spoil, **k: spy(*a, spoil=spoil, **k))
        torch.manual_seed(0)
        losses.append(float(policy.loss(cond, data).detach()))
    return (losses[0], losses[1]), seen["x_t"]


def test_prefix_train_clamps_a_random_prefix_to_the_truth_and_leaves_it_out_of_the_loss(monkeypatch):
    data = torch.from_numpy(chunks(64))
    policy = small_policy(vocab=16, prefix_train=1.0)
    policy.fit(data.numpy())
    steps = policy.tokenizer.token_steps()
    known = policy._training_prefix(64, torch.device("cpu"))
    for row in known:  # p = 1: every row knows the tokens of its first k in [1, T_p) steps, exactly those
        k = int(steps[row].max()) + 1
        assert 1 <= k < 8 and torch.equal(row, steps < k)
    fixed = torch.zeros(64, 16, dtype=torch.bool)
    fixed[:, :6] = True  # the first 3 steps of every row
    monkeypatch.setattr(policy, "_training_prefix", lambda b, device: fixed)
    losses, x_t = loss_with_spoiled_logits(monkeypatch, policy, torch.randn(64, policy.cond_dim), data,
                                           lambda x_t: fixed)
    x1 = policy.tokenizer.encode(data)
    assert torch.equal(x_t[fixed], x1[fixed])  # the known tokens are the truth in x_t
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)  # and their logits do not enter the loss


@pytest.mark.parametrize("label_sigma", [0.0, 1.0])
def test_loss_on_masked_counts_the_mask_tokens_only(monkeypatch, label_sigma):
    data = torch.from_numpy(chunks(64))
    losses = {}
    for loss_on in ("all", "masked"):
        policy = small_policy(vocab=16, source="mask", loss="ce", label_sigma=label_sigma, loss_on=loss_on)
        policy.fit(data.numpy())
        cond = torch.randn(64, policy.cond_dim, generator=torch.Generator().manual_seed(1))
        (losses[loss_on, False], losses[loss_on, True]), x_t = loss_with_spoiled_logits(
            monkeypatch, policy, cond, data, lambda x_t: x_t != 16)  # the visible tokens
        assert bool((x_t == 16).any()) and bool((x_t != 16).any())  # both kinds in the batch
    assert losses["masked", False] == pytest.approx(losses["masked", True], rel=1e-6)  # visible logits left out
    assert losses["all", False] != pytest.approx(losses["all", True], rel=1e-3)  # the paper's loss counts them


def test_prefix_train_and_confidence_unmasking_refuse_what_they_cannot_do():
    with pytest.raises(TrainError, match="prefix_train is a probability"):
        small_policy(prefix_train=1.5)
    with pytest.raises(TrainError, match="no per-step tokens"):
        small_policy(tokenizer="dct", prefix_train=0.5)
    with pytest.raises(TrainError, match="needs source 'mask'"):
        small_policy(source="uniform", unmask="confidence")
    with pytest.raises(TrainError, match="unmask must be one of"):
        small_policy(unmask="sorted")
    with pytest.raises(TrainError, match="loss_on 'masked' counts the loss of mask tokens"):
        small_policy(source="uniform", loss_on="masked")
    with pytest.raises(TrainError, match="loss_on must be one of"):
        small_policy(loss_on="visible")


def test_which_checkpoints_continue_plans_is_known_before_loading_weights():
    from dfmp.train.policies import POLICIES

    cls, shapes = POLICIES.get("dfmp"), {"action_dim": 2, "T_p": 8}
    assert cls.continues_plans({"tokenizer": "bin", "vocab_size": 16}, shapes)
    assert cls.continues_plans({"tokenizer": "dct", "vocab_size": 16}, shapes)  # by guidance
    assert not cls.continues_plans({"tokenizer": "chunkvq", "vocab_size": 16}, shapes)
    assert small_policy(tokenizer="dct").prefix_mode == "guide" and small_policy().prefix_mode == "clamp"
    policy = small_policy(tokenizer="dct", source="mask", unmask="confidence")
    policy.fit(chunks(64))
    out = policy.sample(torch.randn(3, policy.cond_dim), generator=torch.Generator().manual_seed(0))
    assert out.shape == (3, 8, 2) and bool(out.isfinite().all())


def test_a_dct_policy_continues_a_plan_by_guidance():
    """The dct tokenizer has no per-step tokens to clamp: the sampler is steered towards the plan's executed
    steps instead, so the chunk's first rows come out near them (an untrained network: the guidance alone)."""
    policy = small_policy(tokenizer="dct", vocab=64, horizon=16, source="mask", unmask="confidence")
    data = chunks(400, horizon=16)
    policy.fit(data)
    assert policy.prefix_mode == "guide" and policy.supports_prefix
    cond = torch.randn(16, policy.cond_dim)
    plan = torch.from_numpy(data[:16])
    free = policy.sample(cond, generator=torch.Generator().manual_seed(0))
    prefix = policy.prefix_from_actions(plan, 4)
    assert prefix[0].shape == (16, 16, 2) and prefix[1][:, :4].all() and not prefix[1][:, 4:].any()
    guided = policy.sample(cond, generator=torch.Generator().manual_seed(0), prefix=prefix)
    err_free = float((free[:, :4] - plan[:, :4]).abs().mean())
    err_guided = float((guided[:, :4] - plan[:, :4]).abs().mean())
    assert err_guided < 0.25 * err_free, (err_guided, err_free)
    with pytest.raises(TrainError, match="prefix_sigma"):
        small_policy(tokenizer="dct", prefix_sigma=0.0)


def test_the_spectral_layout_runs_the_unet_in_time_and_needs_a_transform_of_time():
    """dct tokens in the ``spectral`` layout: per-frequency embeddings go to time through the DCT basis (the
    U-Net sees T_p time rows of G E channels), and the logits come back per frequency token."""
    policy = small_policy(tokenizer="dct", vocab=16, token_layout="spectral", source="mask", unmask="confidence")
    policy.fit(chunks(200))
    assert policy.layout == "spectral" and policy.input_table() is None
    seen = {}
    real = policy.net.forward

    def spy(h, t, cond):
        seen["h"] = h
        return real(h, t, cond)

    policy.net.forward = spy
    x = torch.full((2, 16), 16)  # every token masked: each frequency row embeds the mask token of its group
    logits = policy.posterior_logits(x, torch.zeros(2), torch.randn(2, policy.cond_dim))
    assert logits.shape == (2, 16, 16) and seen["h"].shape == (2, 8, 2 * 16)
    out = policy.sample(torch.randn(3, policy.cond_dim), generator=torch.Generator().manual_seed(0))
    assert out.shape == (3, 8, 2) and bool(out.isfinite().all())
    with pytest.raises(TrainError, match="'spectral' needs a tokenizer whose positions are a transform of time"):
        small_policy(tokenizer="bin", token_layout="spectral")


def test_decode_window_decodes_the_draw_to_its_local_posterior_mean():
    """With ``decode_window`` w the policy's chunk is the tokenizer's local-mean decode of the same draw (same
    seed: the same tokens) under the logits each token was drawn from; w = 0 is the plain decode; ``auto`` (the
    default) is V // 8 bins for an ordinal tokenizer and none for the others; a non-ordinal tokenizer given a window
    and a bad window are refused."""
    assert small_policy(vocab=32).decode_window == 4 and small_policy("kdtree", vocab=32).decode_window == 0
    policy = small_policy(vocab=32, decode_window=0, decode_smooth=0.0).eval()
    policy.fit(chunks(64))
    cond = policy.obs_encoder({"state": torch.randn(3, 1, 2)})
    record = torch.full((3, policy.num_tokens, 32), float("nan"))
    tokens = policy.sample_tokens(cond, torch.Generator().manual_seed(4), record=record)
    plain = policy.sample(cond, torch.Generator().manual_seed(4))
    assert torch.equal(plain, policy.tokenizer.decode(tokens))
    policy.config["decode_window"] = 3
    local = policy.sample(cond, torch.Generator().manual_seed(4))
    assert torch.allclose(local, policy.tokenizer.decode_local(tokens, record, 3))
    assert not torch.allclose(local, plain)
    assert (local - plain).abs().max() <= 3.5 * float(policy.tokenizer.bin_width.max())  # never beyond the window
    policy.config["decode_window"] = "mode"
    assert policy.decode_window == "mode"
    mode = policy.sample(cond, torch.Generator().manual_seed(4))
    assert torch.allclose(mode, policy.tokenizer.decode_mode(tokens, record))
    for window in (2, "mode"):
        with pytest.raises(TrainError, match="ordinal tokenizer"):
            small_policy("kdtree", decode_window=window)
    for bad in (-1, 1.5, True, "modes"):
        with pytest.raises(TrainError, match="decode_window is 'auto', 'mode' or a whole number"):
            small_policy(decode_window=bad)


@pytest.mark.parametrize("unmask", ["confidence", "random"])
def test_min_p_reaches_every_draw_of_both_samplers(monkeypatch, unmask):
    from dfmp.train.policies.dfmp import flow

    seen = []
    draw = flow._draw

    def spy(logits, temperature, generator, min_p=0.0):
        seen.append(min_p)
        return draw(logits, temperature, generator, min_p)

    monkeypatch.setattr(flow, "_draw", spy)
    policy = small_policy(unmask=unmask, min_p=0.25).eval()
    policy.fit(chunks(64))
    out = policy.predict_normalized({"state": torch.randn(2, 1, 2)}, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out).all() and seen and set(seen) == {0.25}


def test_decode_smooth_low_passes_the_decoded_draw_and_nothing_else():
    """The same draw (same generator) with decode_smooth σ is the unsmoothed chunk through the Gaussian in time."""
    from dfmp.train.policies.dfmp.smoothing import gaussian_in_time

    obs = {"state": torch.randn(3, 1, 2, generator=torch.Generator().manual_seed(1))}
    policy = small_policy(decode_smooth=0.0).eval()
    policy.fit(chunks(64))
    raw = policy.predict_normalized(obs, generator=torch.Generator().manual_seed(0))
    policy.config["decode_smooth"] = 1.5
    smooth = policy.predict_normalized(obs, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(smooth, gaussian_in_time(raw, 1.5), atol=1e-6)
    assert not torch.allclose(smooth, raw)
    second_diff = lambda x: (x[:, 2:] - 2 * x[:, 1:-1] + x[:, :-2]).abs().mean()  # noqa: E731
    assert second_diff(smooth) < second_diff(raw)


@pytest.mark.parametrize("bad", [-0.5, float("nan"), float("inf")])
def test_decode_smooth_must_be_a_finite_sigma(bad):
    with pytest.raises(TrainError, match="decode_smooth is a Gaussian's σ in chunk steps, a finite number >= 0"):
        small_policy(decode_smooth=bad)


def test_held_dims_get_no_tokens_and_come_back_at_their_training_mean(tmp_path):
    """``held_dims``: those action dimensions are left out of the tokens (tokenizer, network input, logits) and every
    chunk holds them at their mean over the fitted chunks; the others train, sample and continue plans as before."""
    data = chunks(64, dim=4)
    data[..., 1] = 0.3 + 0.01 * data[..., 1]  # a dimension the demonstrations barely move
    policy = small_policy(action_dim=4, held_dims=[1]).eval()
    policy.fit(data)
    assert policy.tokenizer.action_dim == 3 and policy.num_tokens == 8 * 3
    np.testing.assert_allclose(float(policy.held_value), data[..., 1].mean(), atol=1e-6)
    loss = policy.compute_loss({"state": torch.randn(8, 1, 2)}, torch.from_numpy(data[:8]))
    assert torch.isfinite(loss)
    obs = {"state": torch.randn(3, 1, 2)}
    out = policy.predict_normalized(obs, generator=torch.Generator().manual_seed(0))
    assert out.shape == (3, 8, 4)
    # the held dimension at its mean (up to decode_smooth's float rounding), the others drawn
    torch.testing.assert_close(out[..., 1], torch.full((3, 8), float(data[..., 1].mean())), atol=1e-5, rtol=0)
    assert out[..., [0, 2, 3]].std() > 0.05
    tokens, mask = policy.prefix_from_actions(torch.from_numpy(data[:3]), known_steps=2)
    assert tokens.shape == (3, 24) and int(mask.sum()) == 3 * 2 * 3
    assert torch.equal(tokens, policy.tokenizer.encode(torch.from_numpy(data[:3][..., [0, 2, 3]])))  # the kept dims' tokens
    drawn = policy.sample_tokens(policy.obs_encoder(obs), torch.Generator().manual_seed(1), steps=5, prefix=(tokens, mask))
    assert torch.equal(drawn[mask], tokens[mask])
    path = tmp_path / "model.safetensors"  # the mean travels with the weights
    save_file({k: v.contiguous() for k, v in policy.state_dict().items()}, str(path))
    fresh = make_policy("dfmp", policy.shapes, policy.checkpoint_config()).eval()
    fresh.load_state_dict(load_file(str(path)))
    assert torch.equal(fresh.predict_normalized(obs, generator=torch.Generator().manual_seed(0)), out)


@pytest.mark.parametrize("bad", [[4], [1, 1], [0, 1, 2, 3], [-1], "1", [True], [1.5]])
def test_held_dims_must_be_distinct_dimensions_that_leave_some_tokenized(bad):
    with pytest.raises(TrainError, match="held_dims"):
        small_policy(action_dim=4, held_dims=bad)
