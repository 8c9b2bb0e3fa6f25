"""int8 GEMMs for batch-1 CPU inference: one (N, K) weight quantized per output row, two kernels.

At batch 1 a U-Net step reads every convolution weight once, so int8 weights (a quarter of fp32's
bytes) are what makes a paper-size DFMP chunk fast on a CPU. Two CPU kernels of PyTorch take them:

* ``"dynamic"`` — fbgemm's dynamic int8 linear (``quantized::linear_dynamic``): the activations are
  quantized too, per call, to 7-bit unsigned integers with one scale and zero point for the whole
  (M, K) input (``reduce_range``: AVX2 without VNNI sums two u8·s8 products in int16, which 8 bits
  would overflow), and the product runs in integers. Measured on an AVX2-only AMD EPYC, one thread,
  (4, 5120) x (5120, 1024): 0.31 ms, against 0.92 ms for the weight-only kernel and 2.15 ms fp32.
* ``"weight_only"`` — ``_weight_int8pack_mm``: int8 weights, bf16 activations and products. Used where
  fbgemm is not PyTorch's quantized engine (e.g. ARM's qnnpack) or its ops are gone (PyTorch marks the
  quantized-tensor API deprecated). It needs K a multiple of :data:`WEIGHT_ONLY_K_MULTIPLE`.

Both quantize symmetrically per row: ``q = round(w / s)``, ``s = max|w_row| / 127``, each weight within
``s / 2``. The product ``ŵ·x̂`` differs from ``w·x`` by ``(w - ŵ)·x + ŵ·(x - x̂)``: the weights' share is
within ``s/2 · Σ|x|``, the activations' (dynamic only) within ``s_x · Σ|ŵ|`` with ``s_x = range(x) / 127``.

The kernels are called through custom ops (``dfmp::int8_dynamic_linear``, ``dfmp::int8_weight_only_linear``)
so that ``torch.compile`` keeps each as one opaque call: inductor cannot trace fbgemm's packed-weight object
(a graph break per layer), and it hands the weight-only kernel strided views, which it refuses. fbgemm's
packed weights are kept in a table keyed by an integer handle that the op takes; an entry lives as long
as its :class:`Int8Weight`'s int8 tensor.

Imports: torch only.
"""

from __future__ import annotations

import itertools
import warnings
import weakref
from dataclasses import dataclass

import torch
from torch import Tensor

KERNELS = ("dynamic", "weight_only")
"""The int8 kernels, fastest first (see the module docstring)."""
WEIGHT_ONLY_K_MULTIPLE = 16
"""PyTorch's weight-only int8 CPU kernel needs K (C_in·k) a multiple of this. Measured (torch 2.14.1): on an
AVX2-only CPU K = 33 gave NaN, 35 and 36 a segmentation fault; on an AVX-512 one (Zen 4) every K that is not a
multiple of 16 failed (K = 8, 24, 40, 120, 136: a segmentation fault for 16 input rows, non-finite output for one),
every multiple of 16 from 16 to 5120 was right for 1 to 33 rows. A layer with another K stays float on that kernel."""

_PACKED: dict[int, object] = {}
"""handle -> fbgemm's packed weight (a ``LinearPackedParamsBase`` script object)."""
_HANDLES = itertools.count()

_LIB = torch.library.Library("dfmp", "FRAGMENT")
_LIB.define("int8_dynamic_linear(Tensor x, Tensor qweight, int handle) -> Tensor")
_LIB.define("int8_weight_only_linear(Tensor x, Tensor qweight, Tensor scale) -> Tensor")


def _dynamic_linear(x: Tensor, qweight: Tensor, handle: int) -> Tensor:
    return torch.ops.quantized.linear_dynamic(x.float().contiguous(), _PACKED[handle], True)


def _weight_only_linear(x: Tensor, qweight: Tensor, scale: Tensor) -> Tensor:
    return torch._weight_int8pack_mm(x.to(torch.bfloat16).contiguous(), qweight, scale).float()


# registered with the low-level Library API: with the op made by ``torch.library.custom_op`` instead, a compiled
# paper-size DFMP chunk (320 calls of the op) took 111.5 ms against 92.3 ms (two consecutive runs, one thread)
_LIB.impl("int8_dynamic_linear", _dynamic_linear, "CPU")
_LIB.impl("int8_weight_only_linear", _weight_only_linear, "CPU")


@torch.library.register_fake("dfmp::int8_dynamic_linear")
def _dynamic_shape(x: Tensor, qweight: Tensor, handle: int) -> Tensor:
    return x.new_empty(x.shape[0], qweight.shape[0], dtype=torch.float32)


@torch.library.register_fake("dfmp::int8_weight_only_linear")
def _weight_only_shape(x: Tensor, qweight: Tensor, scale: Tensor) -> Tensor:
    return x.new_empty(x.shape[0], qweight.shape[0], dtype=torch.float32)


def dynamic_available() -> bool:
    """Whether the ``"dynamic"`` kernel runs here: PyTorch's quantized engine is fbgemm (``x86`` or
    ``fbgemm``) and its dynamic linear ops exist."""
    try:
        return torch.backends.quantized.engine in ("x86", "fbgemm") and hasattr(torch.ops.quantized, "linear_dynamic")
    except (AttributeError, RuntimeError):
        return False


def default_kernel() -> str:
    """``"dynamic"`` where :func:`dynamic_available`, else ``"weight_only"``."""
    return "dynamic" if dynamic_available() else "weight_only"


@dataclass(frozen=True)
class Int8Weight:
    """An (N, K) weight quantized per output row for one kernel (:func:`quantize_rows`).

    ``qweight`` (N, K) int8; ``scale`` (N,) float32 (``"dynamic"``) or bf16 (``"weight_only"``), the weight
    of row n being ``qweight[n] · scale[n]``; ``handle`` the packed weight's key (``"dynamic"``), else -1."""

    qweight: Tensor
    scale: Tensor
    kernel: str
    handle: int = -1

    def __deepcopy__(self, memo: dict) -> Int8Weight:
        # immutable, and its packed weight lives as long as this qweight: a copy of a quantized network shares it
        return self

    def dequantized(self) -> Tensor:
        """The weight the kernel multiplies with, (N, K) float32."""
        return self.qweight.float() * self.scale.float()[:, None]


def quantize_rows(w: Tensor, kernel: str | None = None) -> Int8Weight | None:
    """``w`` (N, K) float -> its per-row int8 copy for ``kernel`` (default :func:`default_kernel`), or None
    where that kernel cannot take this K (weight-only: K not a multiple of :data:`WEIGHT_ONLY_K_MULTIPLE`)."""
    kernel = kernel or default_kernel()
    if kernel not in KERNELS:
        raise ValueError(f"int8 kernel must be one of {KERNELS}, got {kernel!r}")
    w = w.detach().float()
    if kernel == "weight_only" and w.shape[1] % WEIGHT_ONLY_K_MULTIPLE:
        return None
    scale = w.abs().amax(dim=1).clamp_min(1e-12) / 127.0
    if kernel == "weight_only":
        # the kernel takes bf16 scales: round max|w_row| / 127 up to a bf16 value (x (1 + 2^-7) outweighs
        # bf16's rounding of at most 2^-8), so that |w| / s <= 127 and every weight is within s/2
        scale = (scale * (1 + 2**-7)).to(torch.bfloat16)
    q = torch.round(w / scale.float()[:, None]).clamp(-127, 127).to(torch.int8).contiguous()
    if kernel == "weight_only":
        return Int8Weight(q, scale, kernel)
    with warnings.catch_warnings():  # PyTorch warns that quantized tensors are deprecated; fbgemm's ops take one
        warnings.simplefilter("ignore", UserWarning)
        qt = torch._make_per_channel_quantized_tensor(q, scale.double(), torch.zeros(len(q), dtype=torch.long), 0)
        packed = torch.ops.quantized.linear_prepack(qt, None)
    handle = next(_HANDLES)
    _PACKED[handle] = packed
    weakref.finalize(q, _PACKED.pop, handle, None)
    return Int8Weight(q, scale, kernel, handle)


def int8_matmul(x: Tensor, weight: Int8Weight) -> Tensor:
    """``x`` (M, K) float times ``weight`` transposed -> (M, N) float32, by ``weight``'s kernel."""
    if weight.kernel == "dynamic":
        return torch.ops.dfmp.int8_dynamic_linear(x, weight.qweight, weight.handle)
    return torch.ops.dfmp.int8_weight_only_linear(x, weight.qweight, weight.scale)
