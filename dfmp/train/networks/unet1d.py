"""Diffusion Policy's conditional 1-D U-Net (Chi et al., 2023) with FiLM conditioning.

Every residual block modulates its first convolution's output with a per-channel scale and bias
(FiLM) computed from ``[time embedding; observation features]``. Since the linear map over the
concatenation splits into a time part and an observation part, the observation part is computed
once per chunk by :meth:`ConditionalUnet1D.encode_cond` and reused at every sampler step
(:class:`CondCache`). The time part depends on t alone, and a sampler visits the same few t every chunk
(t = i / n), so at inference it is computed once per t and kept (:class:`WeightMemo`) until the weights
change: a step then reads only the convolution weights.

Shapes: B batch, T sequence length (T_p actions, or K tokens for DFMP), C channels.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dfmp.train.errors import TrainError
from dfmp.train.networks.int8 import Int8Weight, int8_matmul, quantize_rows

TIME_SCALE = 1000.0
"""Time t in [0, 1] is multiplied by this before the sinusoidal embedding (DDPM step indices)."""


class WeightMemo:
    """Values computed from weights alone, kept while those weights are unchanged, at inference only.

    ``get(key, weights, compute)`` returns what ``compute()`` returned for ``key`` while every tensor of
    ``weights`` keeps its storage and version: an optimizer step or ``load_state_dict`` bumps a tensor's
    version and ``.to()`` gives it new storage, and either empties the memo. With autograd on (training)
    nothing is kept. At most ``capacity`` values (then it starts over).
    """

    def __init__(self, capacity: int = 256) -> None:
        self.capacity = capacity
        self._weights: tuple = ()
        self._values: dict = {}

    def get(self, key, weights, compute):
        if torch.is_grad_enabled():
            return compute()
        state = tuple((w.data_ptr(), w._version) for w in weights)
        if state != self._weights:
            self._values.clear()
            self._weights = state
        if key not in self._values:
            if len(self._values) >= self.capacity:
                self._values.clear()
            self._values[key] = compute()
        return self._values[key]


@dataclass(frozen=True)
class CondCache:
    """The observation's part of every FiLM layer, ``film[i]`` of shape (B, 2·C_i), in block order."""

    film: tuple[Tensor, ...]

    @property
    def batch_size(self) -> int:
        return self.film[0].shape[0]


@dataclass(frozen=True)
class FirstLayerInput:
    """The U-Net input with the first residual block's two linear maps already applied: ``conv`` (B, C_0, T')
    the first convolution's output (before its GroupNorm) and ``residual`` (B, C_0, T') the block's skip, for
    the input padded to T' (a multiple of the stride); ``length`` T, the output's length. Built by
    :meth:`TokenInputTable.first_layer` for token inputs, where both maps are table lookups."""

    conv: Tensor
    residual: Tensor
    length: int


@dataclass(frozen=True)
class TokenInputTable:
    """``embed -> first convolution`` (and its skip) of a U-Net whose input is G concatenated embeddings.

    For an input ``x[b, t] = concat_g E_g[tok[b, t, g]]`` (E_g of shape (S, E)) the first convolution is

        conv[b, :, t] = bias + sum_{j < k} sum_{g < G} W_j[:, g] E_g[tok[b, t + j - k // 2, g]]

    (zero outside the sequence), so with ``table[g, j, v] = W_j[:, g] E_g[v]`` it is a sum of G·k rows of a
    lookup table (one ``embedding_bag``) instead of a (G·E·k)-deep product per step; the 1×1 skip is the
    same with k = 1. Exact up to float rounding. ``rows`` (G·k·(S + 1), 2·C_0): per (group, tap, token) the
    [convolution, skip] contributions (row S of each block is the zero padding); ``bias`` (2·C_0,).
    Build once per chunk with :meth:`ConditionalUnet1D.token_input_table` (weights change in training).
    """

    rows: Tensor
    bias: Tensor
    offsets: Tensor  # (G, k) first row of each (group, tap) block
    states: int  # S: token values per group; index S is the zero padding row
    kernel_size: int
    stride: int

    def first_layer(self, tokens: Tensor) -> FirstLayerInput:
        """tokens (B, T, G) int in [0, S) -> the first block's inputs (:class:`FirstLayerInput`)."""
        b, length, groups = tokens.shape
        k, half = self.kernel_size, self.kernel_size // 2
        pad = (-length) % self.stride
        tok = tokens.long()
        if pad:  # the U-Net edge-pads its input: repeat the last step's tokens
            tok = torch.cat([tok, tok[:, -1:].expand(b, pad, groups)], dim=1)
        tok = F.pad(tok.transpose(1, 2), (half, half), value=self.states)  # (B, G, T' + k - 1)
        idx = tok.unfold(2, k, 1) + self.offsets[None, :, None, :]  # (B, G, T', k)
        t_pad = idx.shape[2]
        idx = idx.permute(0, 2, 1, 3).reshape(b * t_pad, groups * k)
        out = F.embedding_bag(idx, self.rows, mode="sum") + self.bias  # (B·T', 2·C_0)
        out = out.reshape(b, t_pad, -1).transpose(1, 2)
        c = out.shape[1] // 2
        return FirstLayerInput(out[:, :c], out[:, c:], length)


class SinusoidalEmbedding(nn.Module):
    """t (B,) float -> (B, dim) sin/cos features of ``t · TIME_SCALE``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 2 or dim % 2:
            raise TrainError(f"step embedding dim must be even and >= 2, got {dim}")
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        # computed in fp32 every call (no buffer), so bf16 weights do not round the frequencies
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / (half - 1))
        arg = (t.float() * TIME_SCALE)[:, None] * freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class _GemmConv(abc.ABC):
    """What :class:`MatmulConv1d` and :class:`MatmulConvTranspose1d` share: the convolution as one GEMM
    ``(M, K) -> (M, N)`` against a weight viewed as (N, K), in the weight's dtype or in int8.

    :meth:`quantize_int8` keeps, beside the float weight (the state dict is unchanged), a copy with one
    symmetric int8 scale per output row (:mod:`dfmp.train.networks.int8`): a batch-1 step then reads a
    quarter of fp32's bytes. A layer the int8 kernel cannot take keeps its float weight.
    """

    int8: Int8Weight | None = None
    """The int8 copy after :meth:`quantize_int8`, else None. A copy of the weight at that call, used without
    autograd (inference): quantize again after the weights change."""
    keep_float: bool = False
    """Left fp32 by :func:`quantize_conv_weights` and :func:`cast_conv_weights`: the U-Net's output layer.
    Measured on a trained DFMP (``avoid``, 240 network calls of real chunks): in int8 that one layer carried
    2/3 of the network's error in the posterior (mean total variation 0.0098 of 0.0146 on the dynamic kernel;
    on the weight-only one its bf16 output rounds the logits, 0.0107 -> 0.0032 with it float), at under 1 % of
    the paper U-Net's weights."""

    @abc.abstractmethod
    def gemm_weight(self) -> Tensor:
        """The weight viewed as (N, K) = (output channels or taps, input features), without a copy."""

    def quantize_int8(self, kernel: str | None = None) -> None:
        """Keep an int8 copy of the weight for ``kernel`` (``"dynamic"`` or ``"weight_only"``, default
        :func:`~dfmp.train.networks.int8.default_kernel`), or none where that kernel cannot take it."""
        self.int8 = quantize_rows(self.gemm_weight(), kernel)

    def gemm(self, cols: Tensor, bias: Tensor | None) -> Tensor:
        """cols (M, K) -> (M, N) in cols' dtype, plus ``bias`` (N,) when given."""
        if self.int8 is not None:
            out = int8_matmul(cols, self.int8).to(cols.dtype)
            return out if bias is None else out + bias.to(out.dtype)
        w = self.gemm_weight()
        return F.linear(cols.to(w.dtype), w, None if bias is None else bias.to(w.dtype)).to(cols.dtype)


class MatmulConv1d(_GemmConv, nn.Conv1d):
    """``nn.Conv1d`` (same parameters and state dict) computed as im2col + one matrix product.

    At batch 1 the U-Net reads every weight once per step; on CPU PyTorch's direct Conv1d kernels
    reach a fraction of memory bandwidth (and get slower in bf16), while a GEMM over the unfolded
    input streams the weights at full speed and uses AMX in bf16 (measured here: 1024->1024, k=5,
    T=4: 5.8 ms Conv1d fp32, 6.3 ms bf16, 0.83 ms GEMM bf16). Used without autograd (inference);
    training keeps PyTorch's kernels, which were ~10 % faster at batch 64. Weight (C_out, C_in, k) is
    viewed as (C_out, C_in·k) without a copy; only the small activation is rearranged.
    """

    def forward(self, x: Tensor) -> Tensor:
        # with autograd on (training) PyTorch's kernels are as fast or faster here: keep them
        if torch.is_grad_enabled() or self.groups != 1 or self.dilation != (1,) or self.padding_mode != "zeros":
            return super().forward(x)
        return self.matmul_forward(x)

    def gemm_weight(self) -> Tensor:
        return self.weight.reshape(self.out_channels, -1)

    def matmul_forward(self, x: Tensor) -> Tensor:
        """x (B, C_in, T) -> (B, C_out, T_out) by im2col + GEMM (differentiable in float weights)."""
        k, stride, pad = self.kernel_size[0], self.stride[0], self.padding[0]
        if pad:
            x = F.pad(x, (pad, pad))
        cols = x.unfold(2, k, stride)  # (B, C_in, T_out, k)
        b, c, t_out, _ = cols.shape
        out = self.gemm(cols.permute(0, 2, 1, 3).reshape(b * t_out, c * k), self.bias)
        return out.reshape(b, t_out, self.out_channels).transpose(1, 2)


class MatmulConvTranspose1d(_GemmConv, nn.ConvTranspose1d):
    """``nn.ConvTranspose1d`` (same state dict) as one matrix product plus an overlap-add (``F.fold``).

    Weight (C_in, C_out, k) is viewed as (C_in, C_out·k): each input step emits k output taps that
    are added at stride ``s``, then ``padding`` steps are cropped from both ends.
    """

    def forward(self, x: Tensor, output_size: list[int] | None = None) -> Tensor:
        if torch.is_grad_enabled() or self.groups != 1 or self.dilation != (1,) or self.output_padding != (0,) \
                or output_size:
            return super().forward(x, output_size)
        return self.matmul_forward(x)

    def gemm_weight(self) -> Tensor:
        return self.weight.reshape(self.in_channels, -1).t()

    def matmul_forward(self, x: Tensor) -> Tensor:
        """x (B, C_in, T) -> (B, C_out, stride·(T-1) + k - 2·padding) by GEMM + overlap-add."""
        k, stride, pad = self.kernel_size[0], self.stride[0], self.padding[0]
        b, c_in, t = x.shape
        taps = self.gemm(x.transpose(1, 2).reshape(b * t, c_in), None).reshape(b, t, -1)  # (B, T, C_out·k)
        full = (t - 1) * stride + k
        out = F.fold(taps.transpose(1, 2), output_size=(1, full), kernel_size=(1, k), stride=(1, stride))
        out = out.reshape(b, self.out_channels, full)[:, :, pad : full - pad]
        return out if self.bias is None else out + self.bias.to(x.dtype)[None, :, None]


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish on (B, C, T)."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(
            MatmulConv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_ch),
            nn.Mish(),
        )


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; FiLM (scale, bias) after the first, from time and observation features."""

    def __init__(self, in_ch: int, out_ch: int, step_dim: int, obs_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.out_ch = out_ch
        self.blocks = nn.ModuleList(
            [Conv1dBlock(in_ch, out_ch, kernel_size, n_groups), Conv1dBlock(out_ch, out_ch, kernel_size, n_groups)]
        )
        self.time_proj = nn.Linear(step_dim, 2 * out_ch, bias=False)
        self.obs_proj = nn.Linear(obs_dim, 2 * out_ch) if obs_dim > 0 else None
        self.obs_bias = None if obs_dim > 0 else nn.Parameter(torch.zeros(2 * out_ch))
        self.residual = MatmulConv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def obs_film(self, cond_act: Tensor) -> Tensor:
        """Mish-activated observation features (B, obs_dim) -> (B, 2·C)."""
        if self.obs_proj is None:
            return self.obs_bias[None, :].expand(cond_act.shape[0], -1)
        return self.obs_proj(cond_act)

    def forward(self, x: Tensor, time_film: Tensor, obs_film: Tensor) -> Tensor:
        """x (B, C_in, T), the time and observation parts of FiLM (B, 2·C) each -> (B, C, T)."""
        return self.forward_projected(self.blocks[0][0](x), self.residual(x), time_film, obs_film)

    def forward_projected(self, conv: Tensor, residual: Tensor, time_film: Tensor, obs_film: Tensor) -> Tensor:
        """The block from its first convolution's output ``conv`` and its skip ``residual`` (both (B, C, T))."""
        first = self.blocks[0]
        out = first[2](first[1](conv))  # GroupNorm, Mish
        film = (obs_film + time_film).unsqueeze(-1)
        scale, bias = film[:, : self.out_ch], film[:, self.out_ch :]
        out = self.blocks[1](scale * out + bias)
        return out + residual

    def input_maps(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The two linear maps of the input, fp32: convolution weight (C, C_in, k) and bias (C,), skip weight
        (C, C_in) and bias (C,) (the identity when C_in = C)."""
        conv = self.blocks[0][0]
        w, b = conv.weight.float(), conv.bias.float()
        if isinstance(self.residual, nn.Identity):
            rw, rb = torch.eye(self.out_ch, device=w.device), torch.zeros(self.out_ch, device=w.device)
        else:
            rw, rb = self.residual.weight.float()[:, :, 0], self.residual.bias.float()
        return w, b, rw, rb


class ConditionalUnet1D(nn.Module):
    """The conditional 1-D U-Net over a sequence (B, T, input_dim) -> (B, T, output_dim).

    Args:
        input_dim: channels per step of the input (D_a for actions, E for token embeddings).
        output_dim: channels per step of the output (D_a, or V logits per token).
        cond_dim: size of the flat observation feature vector (B, cond_dim); may be 0.
        down_dims: channels per U-Net level (paper: 256, 512, 1024).
        kernel_size: temporal convolution kernel (paper: 5).
        n_groups: GroupNorm groups (paper: 8).
        step_embed_dim: size of the time embedding (paper: 256).

    T need not be a multiple of 2**(levels-1): the input is edge-padded and the output cropped.
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        cond_dim: int,
        down_dims: tuple[int, ...] | list[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 256,
    ) -> None:
        super().__init__()
        down_dims = tuple(int(d) for d in down_dims)
        for name, value in (("input_dim", input_dim), ("output_dim", output_dim)):
            if value < 1:
                raise TrainError(f"{name} must be >= 1, got {value}")
        if cond_dim < 0:
            raise TrainError(f"cond_dim must be >= 0, got {cond_dim}")
        if not down_dims or any(d < 1 or d % n_groups for d in down_dims):
            raise TrainError(f"down_dims must be non-empty multiples of n_groups={n_groups}, got {list(down_dims)}")
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise TrainError(f"kernel_size must be odd and >= 1, got {kernel_size}")
        self.input_dim, self.output_dim, self.cond_dim = input_dim, output_dim, cond_dim
        self.down_dims = down_dims
        dsed = step_embed_dim
        self.step_encoder = nn.Sequential(
            SinusoidalEmbedding(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
        )

        def block(i: int, o: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(i, o, dsed, cond_dim, kernel_size, n_groups)

        all_dims = (input_dim, *down_dims)
        in_out = list(zip(all_dims[:-1], all_dims[1:], strict=True))
        self.down = nn.ModuleList()
        for ind, (din, dout) in enumerate(in_out):
            last = ind == len(in_out) - 1
            down = nn.Identity() if last else MatmulConv1d(dout, dout, 3, 2, 1)
            self.down.append(nn.ModuleList([block(din, dout), block(dout, dout), down]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        for din, dout in reversed(in_out[1:]):
            up = MatmulConvTranspose1d(din, din, 4, 2, 1)
            self.up.append(nn.ModuleList([block(dout * 2, din), block(din, din), up]))
        start = down_dims[0]
        self.final = nn.Sequential(Conv1dBlock(start, start, kernel_size, n_groups), MatmulConv1d(start, output_dim, 1))
        self.final[1].keep_float = True  # the output (DFMP: the logits) stays fp32 in int8 and bf16 networks
        self._blocks = [m for m in self.modules() if isinstance(m, ConditionalResidualBlock1D)]
        self.stride = 2 ** (len(down_dims) - 1)
        self._time_memo = WeightMemo()
        self._time_weights = [p for m in (self.step_encoder, *(b.time_proj for b in self._blocks)) for p in m.parameters()]
        self._compiled_trunk = None  # set by compile_networks

    def encode_cond(self, cond: Tensor) -> CondCache:
        """Observation features (B, cond_dim) -> the observation part of every FiLM layer."""
        if cond.ndim != 2 or cond.shape[1] != self.cond_dim:
            raise TrainError(f"cond must have shape (B, {self.cond_dim}), got {tuple(cond.shape)}")
        act = F.mish(cond.float())
        return CondCache(tuple(b.obs_film(act) for b in self._blocks))

    def time_films(self, t: Tensor) -> tuple[Tensor, ...]:
        """t (B,) in [0, 1] -> the time part of every FiLM layer, ``(B, 2·C_i)`` each in block order (fp32)."""
        act = F.mish(self.step_encoder(t.float()))
        return tuple(b.time_proj(act) for b in self._blocks)

    def _time_films_of(self, t: Tensor) -> tuple[Tensor, ...]:
        """:meth:`time_films`, kept per t value at inference when every row of the batch has the same t."""
        if torch.is_grad_enabled() or t.numel() == 0 or not bool((t == t[0]).all()):
            return self.time_films(t)
        films = self._time_memo.get((float(t[0]), t.device), self._time_weights, lambda: self.time_films(t[:1]))
        return tuple(f.expand(t.shape[0], -1) for f in films)

    def first_layer(self, x: Tensor) -> FirstLayerInput:
        """x (B, T, input_dim) -> the first block's convolution and skip applied to it, edge-padded to a
        multiple of the stride (what :meth:`TokenInputTable.first_layer` gives for token inputs)."""
        if x.ndim != 3 or x.shape[2] != self.input_dim:
            raise TrainError(f"x must have shape (B, T, {self.input_dim}), got {tuple(x.shape)}")
        length = x.shape[1]
        h = x.float().transpose(1, 2)
        pad = (-length) % self.stride
        if pad:
            h = F.pad(h, (0, pad), mode="replicate")
        first = self.down[0][0]
        return FirstLayerInput(first.blocks[0][0](h), first.residual(h), length)

    def token_input_table(self, embed: Tensor) -> TokenInputTable:
        """The first layer as lookup tables for an input of G concatenated embeddings, ``embed`` (G, S, E) with
        G·E = input_dim (:class:`TokenInputTable`); computed in fp32 from the current weights."""
        groups, states, dim = embed.shape
        if groups * dim != self.input_dim:
            raise TrainError(f"embed (G, S, E) must have G·E = input_dim = {self.input_dim}, got {tuple(embed.shape)}")
        w, b, rw, rb = self.down[0][0].input_maps()
        k, c = w.shape[2], w.shape[0]
        emb = embed.float()
        wg = w.reshape(c, groups, dim, k)
        conv = torch.einsum("cgek,gse->gksc", wg, emb)  # (G, k, S, C)
        skip = torch.einsum("cge,gse->gsc", rw.reshape(c, groups, dim), emb)  # (G, S, C)
        rows = emb.new_zeros(groups, k, states + 1, 2 * c)  # row S of each block: zero padding
        rows[:, :, :states, :c] = conv
        rows[:, k // 2, :states, c:] = skip  # the skip reads the centre tap's step
        offsets = torch.arange(groups * k, device=emb.device).reshape(groups, k) * (states + 1)
        return TokenInputTable(rows.reshape(-1, 2 * c), torch.cat([b, rb]), offsets, states, k, self.stride)

    def forward(self, x: Tensor | FirstLayerInput, t: Tensor, cond: Tensor | CondCache) -> Tensor:
        """x (B, T, input_dim) or its :class:`FirstLayerInput`, t (B,) in [0, 1] or scalar, cond (B, cond_dim)
        or its cache -> (B, T, output_dim).

        Activations are fp32; convolution weights may be bf16 (:func:`cast_conv_weights`), in which
        case each convolution's GEMM runs in bf16 and returns fp32.
        """
        out_dtype = torch.float32 if isinstance(x, FirstLayerInput) else x.dtype
        if not isinstance(x, FirstLayerInput):
            x = self.first_layer(x)
        cache = cond if isinstance(cond, CondCache) else self.encode_cond(cond)
        t = torch.as_tensor(t, device=x.conv.device).float()
        if t.ndim == 0:
            t = t.expand(x.conv.shape[0])
        trunk = self._compiled_trunk or self.trunk
        return trunk(x, self._time_films_of(t), cache.film).to(out_dtype)

    def trunk(self, x: FirstLayerInput, time_films: tuple[Tensor, ...], obs_films: tuple[Tensor, ...]) -> Tensor:
        """The U-Net after its first layer: x, both parts of every FiLM layer ((B, 2·C_i) each, block order)
        -> (B, T, output_dim) fp32. What :func:`compile_networks` compiles."""
        films = zip(time_films, obs_films, strict=True)
        skips = []
        for level, (res1, res2, down) in enumerate(self.down):
            if level == 0:
                h = res1.forward_projected(x.conv, x.residual, *next(films))
            else:
                h = res1(h, *next(films))
            h = res2(h, *next(films))
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, *next(films))
        for res1, res2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = res1(h, *next(films))
            h = up(res2(h, *next(films)))
        out = self.final(h)[:, :, : x.length]
        return out.transpose(1, 2)


def unet_from_config(input_dim: int, output_dim: int, cond_dim: int, config: dict) -> ConditionalUnet1D:
    """Build a U-Net from a policy config's ``"unet"`` section (keys as the constructor's)."""
    allowed = {"down_dims", "kernel_size", "n_groups", "step_embed_dim"}
    section = dict(config.get("unet", {}))
    unknown = set(section) - allowed
    if unknown:
        raise TrainError(f"unknown unet config keys {sorted(unknown)}; allowed: {sorted(allowed)}")
    return ConditionalUnet1D(input_dim, output_dim, cond_dim, **section)


def cast_conv_weights(module: nn.Module, dtype: torch.dtype) -> nn.Module:
    """Store the U-Net convolution weights of ``module`` (any policy) in ``dtype``, e.g. bf16 for
    batch-1 CPU inference: those weights are nearly all the bytes read per step, and the GEMMs run
    in bf16 (AMX) while GroupNorm, Mish, FiLM, the output layer (:attr:`_GemmConv.keep_float`: a bf16 GEMM
    rounds its output, the logits, to bf16) and the sampler stay fp32. Returns ``module``."""
    for m in module.modules():
        if isinstance(m, MatmulConv1d | MatmulConvTranspose1d) and not m.keep_float:
            m.to(dtype)
    return module


def quantize_conv_weights(module: nn.Module, kernel: str | None = None) -> nn.Module:
    """Give every U-Net convolution of ``module`` (any policy) an int8 copy of its weight for batch-1 CPU
    inference (:meth:`_GemmConv.quantize_int8`, ``kernel`` as there), except the output layer
    (:attr:`_GemmConv.keep_float`): the GEMMs then read int8 weights, while GroupNorm, Mish, FiLM, the first
    layer's token table, the output layer and the sampler stay fp32. Returns ``module``."""
    for m in module.modules():
        if isinstance(m, _GemmConv) and not m.keep_float:
            m.quantize_int8(kernel)
    return module


def compile_networks(module: nn.Module, freeze: bool = False) -> nn.Module:
    """``torch.compile`` (inductor, static shapes) the trunk of every :class:`ConditionalUnet1D` of ``module``
    in place, for batch-1 inference in a long-running process: at batch 1 a U-Net step is a few dozen
    GEMMs wrapped in hundreds of small GroupNorm / Mish / FiLM / pad / dtype-copy kernels, and fusing
    those is what the compiler buys (the first call then takes tens of seconds on a CPU; later calls
    with the same shapes reuse the compiled code). The time part of FiLM stays eager (it is looked up,
    :meth:`ConditionalUnet1D.time_films`).

    ``freeze``: inductor's freezing, which folds the weights into the compiled code as constants and
    repacks them into oneDNN's blocked layout once; the weights must not change afterwards (inference).
    A batch-1 step streams every weight once, and the packed layout streams faster: measured on the
    paper-size U-Net with bf16 weights (AVX-512 CPU, one thread) 1.25-1.3x faster chunks, with a compile
    of ~25 s instead of ~5 s; on the small CPU network in fp32 no measurable change. Returns ``module``."""
    for m in module.modules():
        if isinstance(m, ConditionalUnet1D):
            trunk = torch.compile(m.trunk, dynamic=False)
            m._compiled_trunk = _frozen(trunk) if freeze else trunk
    return module


def _frozen(compiled):
    """``compiled`` called with inductor's freezing on, which the compiler reads when a call traces (the
    first one, or a new shape): dynamo then treats the weights as constants, guarded by identity (so
    another network recompiles instead of reusing these weights), and inductor folds and repacks them."""
    import torch._inductor.config as inductor_config

    def call(*args):
        with inductor_config.patch(freezing=True):
            return compiled(*args)

    return call
