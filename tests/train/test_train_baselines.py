"""Baselines on the shared backbone: losses, samplers, and mode coverage on a bimodal dataset.

The mode-share test trains each policy on CPU (seconds) and samples 200 chunks from the first
observation, where both modes are equally right; the shares are printed (run with -s to see them).
"""

import numpy as np
import pytest
import torch

from dfmp.train.data.synthetic import mode_shares, write_bimodal
from dfmp.train.errors import TrainError
from dfmp.train.inference import InferencePolicy
from dfmp.train.policies import POLICIES, make_policy
from dfmp.train.policies.base import PolicyShapes
from dfmp.train.trainer import TrainConfig, train

torch.set_num_threads(1)

SHAPES = PolicyShapes(obs_dim=2, action_dim=2, T_o=2, T_p=16, T_a=8)
UNET = {"unet": {"down_dims": [16, 32], "step_embed_dim": 16}}


def test_registry_lists_every_policy_and_refuses_unknown_names():
    assert {"dfmp", "diffusion", "flow", "imle"} <= set(POLICIES)
    with pytest.raises(TrainError, match="unknown policy 'difusion'; known: .*diffusion"):
        make_policy("difusion", SHAPES, UNET)
    with pytest.raises(TrainError, match="unknown flow config keys"):
        make_policy("flow", SHAPES, {**UNET, "flow_step": 3})


@pytest.mark.parametrize("name", ["diffusion", "flow", "imle"])
def test_loss_backpropagates_and_sampling_is_seeded(name):
    torch.manual_seed(0)
    policy = make_policy(name, SHAPES, UNET)
    obs = {"state": torch.randn(3, 2, 2)}
    loss = policy.compute_loss(obs, torch.rand(3, 16, 2) * 2 - 1)
    loss.backward()
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.net.parameters())
    policy.eval()
    a = policy.predict_normalized(obs, generator=torch.Generator().manual_seed(1))
    b = policy.predict_normalized(obs, generator=torch.Generator().manual_seed(1))
    c = policy.predict_normalized(obs, generator=torch.Generator().manual_seed(2))
    assert a.shape == (3, 16, 2)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


def test_diffusion_runs_ddpm_and_ddim_step_counts():
    policy = make_policy("diffusion", SHAPES, UNET).eval()
    calls = []
    policy.net.register_forward_hook(lambda *_: calls.append(1))
    cond = policy.obs_encoder({"state": torch.zeros(1, 2, 2)})
    policy.sample(cond)
    assert len(calls) == 100
    calls.clear()
    out = policy.sample(cond, steps=8, scheduler="ddim")
    assert len(calls) == 8 and out.abs().max() <= 1.0 + 1e-5   # clip_sample keeps [-1, 1]


def test_imle_rejects_samples_within_epsilon():
    policy = make_policy("imle", SHAPES, {**UNET, "imle_samples": 4, "imle_epsilon": 10.0})
    loss = policy.compute_loss({"state": torch.zeros(2, 2, 2)}, torch.zeros(2, 16, 2))
    assert float(loss.detach()) == 0.0        # every sample lies within epsilon: all rejected, nothing to pull
    policy = make_policy("imle", SHAPES, {**UNET, "imle_samples": 4, "imle_epsilon": 0.0})
    cond = policy.obs_encoder({"state": torch.zeros(2, 2, 2)})
    torch.manual_seed(5)
    loss = policy.loss(cond, torch.zeros(2, 16, 2))
    torch.manual_seed(5)
    z = torch.randn(8, 16, 2)
    pred = policy.net(z, torch.zeros(8), cond.repeat_interleave(4, 0)).reshape(2, 4, 16, 2)
    expect = pred.pow(2).mean(dim=(2, 3)).min(dim=1).values.mean()
    torch.testing.assert_close(loss, expect)   # the nearest of the m samples is the one pulled


# steps chosen so each trains in seconds here; DFMP's threshold is the (each mode >= 30%)
MODE_RUNS = {
    "flow": dict(steps=200, batch=32, min_share=0.2),
    "diffusion": dict(steps=300, batch=64, min_share=0.2),
    "dfmp": dict(steps=300, batch=64, min_share=0.3),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MODE_RUNS))
def test_bimodal_dataset_gives_both_modes(tmp_path, name):
    assert name in POLICIES, f"policy {name!r} is not registered"
    run = MODE_RUNS[name]
    data = write_bimodal(tmp_path / "bimodal.zarr", episodes=20, length=32)
    train(TrainConfig(dataset=str(data), out=str(tmp_path / "run"), policy=name, preset="tiny",
                      steps=run["steps"], batch_size=run["batch"], lr=3e-3, vocab=32, val_fraction=0.0,
                      progress=False))
    policy = InferencePolicy.load(tmp_path / "run", device="cpu")
    obs = policy.obs_tensors({"state": np.zeros((2, 2), np.float32)})
    obs = {k: v.expand(200, *v.shape[1:]) for k, v in obs.items()}
    shares = mode_shares(policy.predict_batch(obs, generator=torch.Generator().manual_seed(0)))
    print(f"\nmode shares {name}: {shares}")
    assert shares["up"] >= run["min_share"] and shares["down"] >= run["min_share"], shares


def test_flow_inpaints_a_frozen_prefix_during_its_ode_solve():
    """Real-time chunking for the flow baseline: the frozen steps come out exactly, and the steps after them are
    integrated from states whose frozen part lay on the prefix's own path (so they differ from a free draw)."""
    torch.manual_seed(0)
    policy = make_policy("flow", SHAPES, UNET)
    assert policy.SUPPORTS_PREFIX and not policy.PREFIX_BY_DEFAULT
    cond = torch.randn(2, policy.cond_dim)
    plan = torch.rand(2, 16, 2) * 2 - 1
    prefix = policy.prefix_from_actions(plan, 5)
    assert prefix[1][:, :5].all() and not prefix[1][:, 5:].any()
    out = policy.sample(cond, torch.Generator().manual_seed(1), prefix=prefix)
    free = policy.sample(cond, torch.Generator().manual_seed(1))
    assert torch.equal(out[:, :5], plan[:, :5])
    assert not torch.allclose(out[:, 5:], free[:, 5:])
    with pytest.raises(TrainError, match="known_steps must lie in"):
        policy.prefix_from_actions(plan, 17)
