"""The int8 GEMM kernels of batch-1 CPU inference (``dfmp.train.networks.int8``) and the U-Net convolutions on them."""

from __future__ import annotations

import copy
import gc

import pytest
import torch

from dfmp.train.networks import int8
from dfmp.train.networks.unet1d import MatmulConv1d, MatmulConvTranspose1d, quantize_conv_weights

needs_fbgemm = pytest.mark.skipif(not int8.dynamic_available(), reason="needs PyTorch's fbgemm quantized engine (x86)")
KERNELS = [pytest.param("dynamic", marks=needs_fbgemm), "weight_only"]


def _activation_step(x: torch.Tensor) -> torch.Tensor:
    """The dynamic kernel's quantization step of input ``x``: its range (with 0 in it) over 127 levels."""
    return (x.max().clamp_min(0) - x.min().clamp_max(0)) / 127


def _bound(x: torch.Tensor, q: int8.Int8Weight) -> torch.Tensor:
    """(M, N) bound on |x·ŵᵀ quantized - x·wᵀ|: the weights' share s_n/2·Σ|x|, the activations' share
    (dynamic: s_x·Σ|ŵ| with s_x = range(x)/127; weight-only: bf16 rounding of x and of the output, 2^-7·|x|·|ŵ|)."""
    w_hat = q.dequantized()
    weights = x.abs().sum(1, keepdim=True) * q.scale.float()[None, :] / 2
    if q.kernel == "dynamic":
        acts = _activation_step(x) * w_hat.abs().sum(1)[None, :]
    else:
        acts = 2**-7 * x.abs() @ w_hat.abs().T
    return weights + acts + 1e-5


@pytest.mark.parametrize("kernel", KERNELS)
def test_each_int8_weight_is_within_half_a_step_of_its_float_value(kernel):
    w = torch.randn(48, 64, generator=torch.Generator().manual_seed(0))
    q = int8.quantize_rows(w, kernel)
    assert q.kernel == kernel and q.qweight.dtype == torch.int8 and q.qweight.shape == w.shape
    assert q.qweight.abs().max() <= 127 and (q.qweight.abs().amax(1) >= 126).all()   # each row uses its range
    assert ((q.dequantized() - w).abs() <= q.scale.float()[:, None] / 2 + 1e-7).all()


@pytest.mark.parametrize("kernel", KERNELS)
def test_an_int8_product_is_within_its_error_bound_and_not_exact(kernel):
    gen = torch.Generator().manual_seed(1)
    x, w = torch.randn(4, 320, generator=gen), torch.randn(96, 320, generator=gen) * 0.05
    q = int8.quantize_rows(w, kernel)
    got = int8.int8_matmul(x, q)
    want = x @ w.T
    assert got.shape == (4, 96) and got.dtype == torch.float32
    err = (got - want).abs()
    assert 0 < err.max() and (err <= _bound(x, q)).all()
    assert err.mean() < 0.03 * want.abs().mean()   # the bound is loose: measured 1.7 % (dynamic), 0.8 % (weight-only)


@needs_fbgemm
def test_the_weight_only_kernel_refuses_a_k_it_cannot_take_and_the_dynamic_one_takes_it():
    w = torch.randn(16, 35)   # K = 35 crashed the weight-only kernel (segmentation fault; on AVX-512 every K % 16)
    assert int8.quantize_rows(w, "weight_only") is None
    q = int8.quantize_rows(w, "dynamic")
    x = torch.randn(3, 35)
    assert (int8.int8_matmul(x, q) - x @ w.T).abs().max() < (_bound(x, q)).max()
    with pytest.raises(ValueError, match="int8 kernel must be one of"):
        int8.quantize_rows(w, "int4")


@pytest.mark.parametrize("kernel", KERNELS)
def test_both_convolutions_on_int8_match_the_float_ones(kernel):
    """The im2col / overlap-add wiring around the kernel: each convolution with int8 weights is within the
    kernel's bound of the same convolution with the dequantized weights in float, and near the float one."""
    torch.manual_seed(0)
    for conv, x in ((MatmulConv1d(32, 40, 5, padding=2), torch.randn(2, 32, 8)),
                    (MatmulConvTranspose1d(32, 40, 4, 2, 1), torch.randn(2, 32, 4))):
        with torch.inference_mode():
            want = conv(x)
            quantize_conv_weights(conv, kernel)
            got = conv(x)
            q = conv.int8
            conv.int8 = None
            w = conv.gemm_weight().clone()
            conv.gemm_weight().copy_(q.dequantized())   # the view is the weight: float conv with ŵ
            same_weights = conv(x)
            conv.gemm_weight().copy_(w)
        assert got.shape == want.shape and got.dtype == torch.float32
        assert 0 < (got - want).abs().max() < 0.03 * want.abs().max()
        # the activations' share of the error alone (the weights are the same on both sides)
        acts = _activation_step(x) * q.dequantized().abs().sum(1).max() if kernel == "dynamic" else 2**-6 * want.abs().max()
        assert (got - same_weights).abs().max() <= acts + 1e-5


@needs_fbgemm
def test_a_compiled_network_calls_the_int8_kernel_without_a_graph_break():
    """fbgemm's packed weight is an object the compiler cannot trace; the custom op keeps each layer one call."""
    import torch._dynamo as dynamo

    net = torch.nn.Sequential(MatmulConv1d(16, 32, 3, padding=1), torch.nn.Mish(), MatmulConv1d(32, 16, 3, padding=1))
    x = torch.randn(1, 16, 8)
    with torch.inference_mode():
        quantize_conv_weights(net, "dynamic")
        eager = net(x)
        dynamo.reset()
        explained = dynamo.explain(net)(x)
        compiled = torch.compile(net, dynamic=False)(x)
    assert explained.graph_count == 1 and explained.graph_break_count == 0
    assert torch.allclose(compiled, eager, atol=1e-5)


@needs_fbgemm
def test_a_packed_weight_is_freed_with_its_int8_copy():
    q = int8.quantize_rows(torch.randn(8, 16), "dynamic")
    handle = q.handle
    assert handle in int8._PACKED
    net = torch.nn.Sequential(MatmulConv1d(16, 8, 1))
    quantize_conv_weights(net, "dynamic")
    twin = copy.deepcopy(net)   # shares the immutable int8 copy: the original going away leaves it working
    x = torch.randn(1, 16, 4)
    with torch.inference_mode():
        want = net(x)
        del net
        gc.collect()
        assert torch.equal(twin(x), want)
    del q
    gc.collect()
    assert handle not in int8._PACKED


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_unet_keeps_its_output_layer_float_and_quantizes_every_other_convolution(kernel):
    """The output layer carried most of int8's error in a trained DFMP's posterior (``_GemmConv.keep_float``)."""
    from dfmp.train.networks.unet1d import ConditionalUnet1D, _GemmConv

    net = ConditionalUnet1D(16, 24, 16, down_dims=(16, 32), step_embed_dim=16, kernel_size=3, n_groups=8)
    quantize_conv_weights(net, kernel)
    convs = [m for m in net.modules() if isinstance(m, _GemmConv)]
    assert net.final[1].int8 is None and net.final[1].keep_float
    assert all(m.int8 is not None and m.int8.kernel == kernel for m in convs if m is not net.final[1])


def test_a_bf16_unet_keeps_its_output_layer_fp32():
    """A bf16 GEMM rounds its output to bf16: the output layer (DFMP's logits) stays fp32 in ``cast_conv_weights`` too."""
    from dfmp.train.networks.unet1d import ConditionalUnet1D, _GemmConv, cast_conv_weights

    net = ConditionalUnet1D(8, 24, 16, down_dims=(16, 32), step_embed_dim=16, kernel_size=3, n_groups=8)
    cast_conv_weights(net, torch.bfloat16)
    assert net.final[1].weight.dtype == torch.float32
    assert all(m.weight.dtype == torch.bfloat16 for m in net.modules() if isinstance(m, _GemmConv) and m is not net.final[1])
    with torch.inference_mode():
        out = net(torch.randn(1, 16, 8), torch.full((1,), 0.5), torch.randn(1, 16))
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
