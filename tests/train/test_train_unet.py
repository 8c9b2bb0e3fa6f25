"""The conditional U-Net and the observation encoders: shapes, the FiLM cache, bf16, keypoints, crops."""

import pytest
import torch
from torch import nn

from dfmp.train.errors import TrainError
from dfmp.train.networks.obs_encoder import ObsEncoder, SpatialSoftmax, make_camera_encoder
from dfmp.train.networks.unet1d import ConditionalUnet1D, cast_conv_weights, unet_from_config

torch.set_num_threads(1)


def small_unet(**kw) -> ConditionalUnet1D:
    torch.manual_seed(0)
    return ConditionalUnet1D(3, 5, 6, down_dims=(16, 32, 64), kernel_size=5, n_groups=8, step_embed_dim=16, **kw)


@pytest.mark.parametrize("length", [16, 13, 1])
def test_unet_maps_sequence_to_output_dim_for_any_length(length):
    net = small_unet()
    out = net(torch.randn(2, length, 3), torch.rand(2), torch.randn(2, 6))
    assert out.shape == (2, length, 5)
    assert torch.isfinite(out).all()


def test_cached_film_equals_direct_condition_and_condition_matters():
    net = small_unet().eval()
    x, t, cond = torch.randn(4, 16, 3), torch.rand(4), torch.randn(4, 6)
    direct = net(x, t, cond)
    cached = net(x, t, net.encode_cond(cond))
    torch.testing.assert_close(direct, cached)
    assert (net(x, t, cond + 1.0) - direct).abs().max() > 1e-4
    assert (net(x, t * 0.5, cond) - direct).abs().max() > 1e-4


def test_time_film_is_kept_per_t_at_inference_until_the_weights_change():
    """At inference the time part of FiLM is computed once per t value; an optimizer step (an in-place
    update) or new weights recompute it, and training never keeps it."""
    net = small_unet().eval()
    x, cond = torch.randn(2, 16, 3), torch.randn(2, 6)
    calls = []
    original = net.time_films
    net.time_films = lambda t: calls.append(t.shape) or original(t)
    with torch.no_grad():
        first = net(x, torch.full((2,), 0.3), cond)
        again = net(x, torch.full((2,), 0.3), cond)
        assert len(calls) == 1 and calls[0] == (1,)  # one row for the whole batch, once
        torch.testing.assert_close(again, first)
        mixed = net(x, torch.tensor([0.3, 0.7]), cond)  # rows at different t: computed, not kept
        assert len(calls) == 2 and calls[1] == (2,)
        torch.testing.assert_close(mixed[0], first[0])
        net.mid[0].time_proj.weight.add_(0.5)  # what an optimizer step does
        moved = net(x, torch.full((2,), 0.3), cond)
    assert len(calls) == 3 and (moved - first).abs().max() > 1e-4
    fresh = net(x, torch.full((2,), 0.3), cond)  # autograd on: computed every call
    assert len(calls) == 4
    torch.testing.assert_close(fresh, moved)


def test_film_split_is_the_linear_map_of_the_concatenation():
    """Diffusion Policy applies Linear(Mish([t_emb; cond])); our split time/obs projections are that map."""
    net = small_unet()
    block = net.mid[0]
    t_act, c_act = torch.randn(3, 16), torch.randn(3, 6)
    full = nn.Linear(16 + 6, block.time_proj.out_features)
    with torch.no_grad():
        full.weight.copy_(torch.cat([block.time_proj.weight, block.obs_proj.weight], dim=1))
        full.bias.copy_(block.obs_proj.bias)
    torch.testing.assert_close(full(torch.cat([t_act, c_act], 1)), block.time_proj(t_act) + block.obs_film(c_act))


def test_bf16_weights_stay_close_to_fp32():
    net = small_unet().eval()
    x, t, cond = torch.randn(2, 16, 3), torch.rand(2), torch.randn(2, 6)
    ref = net(x, t, cond)
    cast_conv_weights(net, torch.bfloat16)
    assert net.final[0][0].weight.dtype == torch.bfloat16 and net.mid[0].time_proj.weight.dtype == torch.float32
    assert net.final[1].weight.dtype == torch.float32   # the output layer stays fp32 (keep_float)
    with torch.no_grad():
        out = net(x, t, cond)
    assert out.dtype == torch.float32
    assert (out - ref).abs().max() / ref.abs().max() < 0.05


def test_unet_refuses_bad_shapes_and_config():
    net = small_unet()
    with pytest.raises(TrainError, match=r"\(B, T, 3\)"):
        net(torch.randn(2, 16, 4), torch.rand(2), torch.randn(2, 6))
    with pytest.raises(TrainError, match=r"\(B, 6\)"):
        net.encode_cond(torch.randn(2, 7))
    with pytest.raises(TrainError, match="multiples of n_groups"):
        ConditionalUnet1D(2, 2, 4, down_dims=(12, 24))
    with pytest.raises(TrainError, match="unknown unet config keys"):
        unet_from_config(2, 2, 4, {"unet": {"down_dim": [8]}})


def test_unet_paper_size_matches_diffusion_policy_parameter_count():
    """DP's ConditionalUnet1D(input 2, global_cond 20, [256,512,1024], k5, dsed 256): ~65 M parameters."""
    net = ConditionalUnet1D(2, 2, 20)
    n = sum(p.numel() for p in net.parameters())
    assert 60e6 < n < 70e6


def test_spatial_softmax_finds_a_bright_spot():
    ss = SpatialSoftmax(1, 1)
    with torch.no_grad():
        ss.keypoints.weight.fill_(1.0)
        ss.keypoints.bias.zero_()
    feat = torch.zeros(1, 1, 9, 9)
    feat[0, 0, 2, 6] = 50.0  # row 2 (y), column 6 (x)
    x, y = ss(feat)[0].tolist()
    assert x == pytest.approx(-1 + 2 * 6 / 8, abs=1e-3)
    assert y == pytest.approx(-1 + 2 * 2 / 8, abs=1e-3)


@pytest.mark.parametrize("backbone", ["resnet18", "small_cnn"])
def test_camera_encoders_use_group_norm_and_crop_randomly_only_in_training(backbone):
    enc = make_camera_encoder((32, 32), {"backbone": backbone, "crop_ratio": 0.75, "num_kp": 4, "image_feat": 8})
    assert not any(isinstance(m, nn.BatchNorm2d) for m in enc.modules())
    assert any(isinstance(m, nn.GroupNorm) for m in enc.modules())
    img = torch.arange(32 * 32, dtype=torch.float32).reshape(1, 1, 32, 32).expand(64, 3, 32, 32)
    enc.train()
    crops = enc._crop(img)
    assert crops.shape == (64, 3, 24, 24)
    assert len({float(c[0, 0, 0]) for c in crops}) > 10  # different offsets per image
    enc.eval()
    centre = enc._crop(img)
    assert float(centre[0, 0, 0, 0]) == 4 * 32 + 4
    out = enc(torch.randint(0, 255, (2, 32, 32, 3), dtype=torch.uint8))
    assert out.shape == (2, 8)


def test_unknown_image_backbone_is_refused_with_the_choices():
    with pytest.raises(TrainError, match="small_cnn"):
        make_camera_encoder((32, 32), {"backbone": "vit"})


def test_obs_encoder_concatenates_state_and_cameras_over_steps():
    enc = ObsEncoder(3, 2, ("front",), (32, 32), {"state_hidden": [16], "image_feat": 8, "num_kp": 4})
    assert enc.out_dim == 2 * (16 + 8)
    obs = {"state": torch.randn(2, 2, 3), "images/front": torch.zeros(2, 2, 32, 32, 3, dtype=torch.uint8)}
    assert enc(obs).shape == (2, enc.out_dim)
    with pytest.raises(TrainError, match="images/front"):
        enc({"state": obs["state"]})
    with pytest.raises(TrainError, match=r"\(B, 2, 3\)"):
        enc({"state": torch.randn(2, 3, 3), "images/front": obs["images/front"]})


@pytest.mark.parametrize("args", [(8, 16, 5, 1, 2), (16, 16, 3, 2, 1), (8, 4, 1, 1, 0)])
def test_matmul_conv_equals_torch_conv_in_value_and_gradient(args):
    from dfmp.train.networks.unet1d import MatmulConv1d

    torch.manual_seed(1)
    ours, ref = MatmulConv1d(*args), nn.Conv1d(*args)
    ref.load_state_dict(ours.state_dict())
    x = torch.randn(3, args[0], 13, requires_grad=True)
    y_ours, y_ref = ours.matmul_forward(x), ref(x)
    with torch.no_grad():
        torch.testing.assert_close(ours(x), y_ref, rtol=1e-5, atol=1e-5)  # no-grad path = matmul
    torch.testing.assert_close(y_ours, y_ref, rtol=1e-5, atol=1e-5)
    g = torch.randn_like(y_ref)
    (gx_ours,) = torch.autograd.grad(y_ours, x, g)
    (gx_ref,) = torch.autograd.grad(y_ref, x, g)
    torch.testing.assert_close(gx_ours, gx_ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("length", [1, 4, 7])
def test_matmul_transposed_conv_equals_torch(length):
    from dfmp.train.networks.unet1d import MatmulConvTranspose1d

    torch.manual_seed(2)
    ours, ref = MatmulConvTranspose1d(6, 5, 4, 2, 1), nn.ConvTranspose1d(6, 5, 4, 2, 1)
    ref.load_state_dict(ours.state_dict())
    x = torch.randn(2, 6, length)
    with torch.no_grad():
        torch.testing.assert_close(ours(x), ref(x), rtol=1e-5, atol=1e-5)
        assert ours(x).shape == (2, 5, 2 * length)


@pytest.mark.parametrize(("groups", "states", "embed", "length", "kernel", "dims"), [
    (7, 65, 16, 16, 5, (32, 64)),   # a UR5 step: 6 joints + gripper, 64 bins + mask
    (3, 10, 8, 7, 3, (16, 32, 64)),  # length not a multiple of the stride: edge-padded
    (2, 5, 8, 9, 5, (16,)),          # G·E = C_0: the skip is the identity
    (1, 20, 16, 1, 5, (16, 32)),
])
def test_token_input_table_gives_the_embedded_input_s_output(groups, states, embed, length, kernel, dims):
    torch.manual_seed(0)
    net = ConditionalUnet1D(groups * embed, 4, 6, down_dims=dims, kernel_size=kernel, n_groups=4, step_embed_dim=16).eval()
    table_e = torch.randn(groups, states, embed)
    tokens = torch.randint(0, states, (3, length, groups))
    x = table_e[torch.arange(groups), tokens].reshape(3, length, groups * embed)  # concat_g E_g[tok[b, t, g]]
    t, cond = torch.rand(3), torch.randn(3, 6)
    with torch.no_grad():
        direct = net(x, t, cond)
        looked_up = net(net.token_input_table(table_e).first_layer(tokens), t, cond)
        other = net(net.token_input_table(table_e).first_layer((tokens + 1) % states), t, cond)
    assert looked_up.shape == direct.shape
    torch.testing.assert_close(looked_up, direct, atol=1e-5, rtol=1e-5)
    assert (other - direct).abs().max() > 1e-3  # the tokens matter
    with pytest.raises(TrainError, match="G·E = input_dim"):
        net.token_input_table(torch.randn(groups, states, embed + 1))
