"""Load a run folder and predict action chunks in robot units — the same for every policy type.

    policy = InferencePolicy.load("runs/pick_place", device="cpu", dtype="bf16")
    policy.check_compatible(robot="ur5", action_dim=7, action_space="joint")
    chunk = policy.predict({"state": state_window, "images/front": frames})   # (T_p, D_a)
    execute = chunk[policy.action_start : policy.action_start + policy.shapes.T_a]

``state_window`` is (T_o, D_o) float in robot units, oldest first; each ``images/<cam>`` is
(T_o, H, W, 3) uint8; a policy trained with ``--tcp`` (:attr:`InferencePolicy.ee_dim` > 0) also takes ``ee_xyz``
(T_o, 3·n_arms), each arm's TCP position [m] (:class:`dfmp.deploy.runner.PolicyRunner` computes it from the
joints). Row ``action_start = T_o - 1`` of the chunk is the action for the latest observation. ``dtype="bf16"`` stores the U-Net's convolution weights in bfloat16 (half the bytes
read per step, which is what batch-1 latency on a CPU is bound by); ``dtype="int8"`` keeps an int8 copy
of them with one scale per output channel (a quarter of the bytes; CPU only) and multiplies in integers with
the GEMM inputs quantized per call (fbgemm; :mod:`dfmp.train.networks.int8`); normalization, FiLM and the
sampler stay fp32.

The fast path: ``dfmp eval`` / ``dfmp deploy`` load with :data:`FAST_DTYPE` and :data:`FAST_COMPILE`
(``InferencePolicy.load``'s own defaults stay eager fp32): ``dtype="auto"`` (for a large network on a CPU: bf16
GEMMs where the CPU has native bf16, else int8 weights, see :func:`resolve_dtype`) and ``compile=None`` (compile on
CPU, see :func:`resolve_compile`); :meth:`InferencePolicy.warm_up` compiles before the first real
observation. ``python -m dfmp.bench train`` times it against eager fp32 and states its action error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dfmp.train import checkpoint as ckpt
from dfmp.train.data.dataset import EE_KEY
from dfmp.train.data.normalizer import MinMaxNormalizer
from dfmp.train.errors import TrainError
from dfmp.train.networks.unet1d import (
    MatmulConv1d,
    MatmulConvTranspose1d,
    cast_conv_weights,
    compile_networks,
    quantize_conv_weights,
)
from dfmp.train.policies import make_policy
from dfmp.train.policies.base import Policy, PolicyShapes

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
"""The float dtypes the U-Net convolution weights can be stored in."""
DTYPE_NAMES = (*DTYPES, "int8")
"""What ``dtype`` may name besides ``"auto"``: ``"int8"`` is int8 weights and GEMM inputs (CPU only)."""
AUTO_BF16_BYTES = 32 * 2**20
"""``dtype="auto"`` leaves fp32 for bf16 or int8 weights on a CPU when the fp32 convolution weights reach
this (paper size: ~260 MB, where bf16 halved the time of a step on an AMX CPU and int8 cut it to a quarter
on an AVX2 CPU; the small CPU size is as fast or faster in fp32: 35 ms int8 against 33 ms fp32 per compiled chunk)."""
FAST_DTYPE = "auto"
"""The dtype ``dfmp eval`` / ``dfmp deploy`` load with unless told otherwise (``--dtype fp32`` opts out)."""
FAST_COMPILE: bool | None = None
"""``compile`` of ``dfmp eval`` / ``dfmp deploy`` unless told otherwise: None = :func:`resolve_compile`
(``--no-compile`` opts out)."""


def native_bf16_cpu() -> bool:
    """Whether this CPU runs bf16 GEMMs fast (oneDNN's bf16 check: AVX-512 or AMX). Without it a bf16 GEMM
    is emulated: an AVX2-only CPU (AMD Zen 2) ran the paper-size DFMP chunk 1.6x *slower* with bf16
    weights than in fp32."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def amx_cpu() -> bool:
    """Whether this CPU has AMX tiles (Intel Sapphire Rapids and later), where oneDNN runs bf16 GEMMs on them."""
    try:
        return bool(torch.cpu._is_amx_tile_supported())
    except (AttributeError, RuntimeError):
        return False


def check_dtype_name(dtype: str) -> None:
    """TrainError unless ``dtype`` is one of :data:`DTYPE_NAMES` or ``"auto"``."""
    if dtype not in (*DTYPE_NAMES, "auto"):
        raise TrainError(f"dtype must be one of {[*DTYPE_NAMES, 'auto']}, got {dtype!r}")


def resolve_dtype(dtype: str, policy: torch.nn.Module, device: torch.device) -> str:
    """``"auto"`` -> for a network whose convolution weights reach :data:`AUTO_BF16_BYTES` on a CPU: ``"int8"`` where
    fbgemm's dynamic int8 kernel runs (:func:`~dfmp.train.networks.int8.dynamic_available`) and the CPU has no AMX,
    else ``"bf16"`` where it has :func:`native_bf16_cpu`, else ``"int8"``; ``"fp32"`` otherwise. Measured, paper-size
    DFMP chunk, one thread, compiled: on an AVX2-only AMD EPYC int8 3.8-3.9x faster than eager fp32, where bf16 was
    1.6x slower; on an AVX-512 AMD EPYC with native bf16 (Zen 4) int8 47.8 ms against bf16 66.5 ms (eager fp32 224);
    on an AMX CPU bf16 halved a step against fp32 (int8 not measured there, so AMX keeps bf16).
    Other names are returned; TrainError for an unknown one, or for ``"int8"`` off a CPU."""
    check_dtype_name(dtype)
    if dtype == "int8" and device.type != "cpu":
        raise TrainError(f"dtype 'int8' runs on a CPU only (PyTorch's int8 CPU kernels), not on "
                         f"{str(device)!r}; use --dtype auto, fp32 or bf16")
    if dtype != "auto":
        return dtype
    if device.type != "cpu" or conv_weight_bytes(policy) < AUTO_BF16_BYTES:
        return "fp32"
    from dfmp.train.networks.int8 import dynamic_available

    if dynamic_available() and not amx_cpu():
        return "int8"
    return "bf16" if native_bf16_cpu() else "int8"


def resolve_compile(compile: bool | None, device: torch.device) -> bool:
    """``compile`` None -> True on CPU (measured there: 1.2-1.5x faster DFMP chunks at batch 1, same tokens up
    to float rounding), False elsewhere (not measured on a GPU yet); a bool is returned as is."""
    return device.type == "cpu" if compile is None else bool(compile)


def prepare_for_inference(policy: torch.nn.Module, device: torch.device, dtype: str = "fp32",
                          compile: bool | None = False) -> tuple[str, bool]:
    """Put an eval-mode ``policy`` (on ``device``) on the inference path in place: resolve and apply ``dtype``
    (:func:`resolve_dtype`, :func:`~dfmp.train.networks.unet1d.cast_conv_weights` or
    :func:`~dfmp.train.networks.unet1d.quantize_conv_weights`) and ``compile``
    (:func:`resolve_compile`, :func:`~dfmp.train.networks.unet1d.compile_networks`, frozen for bf16 weights,
    where freezing was measured to pay). Returns the (dtype, compiled) applied. The benchmarks time exactly this."""
    dtype = resolve_dtype(dtype, policy, device)
    if dtype == "int8":
        quantize_conv_weights(policy)
    elif dtype != "fp32":
        cast_conv_weights(policy, DTYPES[dtype])
    compiled = resolve_compile(compile, device)
    if compiled:
        compile_networks(policy, freeze=dtype == "bf16")
    return dtype, compiled


def check_finite_settings(options: dict) -> None:
    """Refuse a non-finite number among sampling settings (a NaN temperature would freeze a robot): TrainError."""
    import math

    bad = [f"{k}={v!r}" for k, v in options.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        raise TrainError(f"sampling settings must be finite numbers: {', '.join(bad)}")


def conv_weight_bytes(policy: torch.nn.Module) -> int:
    """Bytes of the U-Net convolution weights of ``policy`` (what a batch-1 step reads)."""
    return sum(m.weight.numel() * m.weight.element_size() for m in policy.modules()
               if isinstance(m, MatmulConv1d | MatmulConvTranspose1d))


def inference_device(device: str | None) -> torch.device:
    """``device`` (default CUDA when present) as a torch device; TrainError for a bad name or absent CUDA."""
    try:
        dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    except (RuntimeError, TypeError, ValueError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda", "mps"):
        raise TrainError(f"--device must be cpu, cuda, cuda:N or mps, got {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TrainError(f"--device {device!r} asks for CUDA but no CUDA device is available; use --device cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise TrainError(f"--device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return dev


class InferencePolicy:
    """A trained policy with its normalizers and checkpoint metadata, ready for batch-1 prediction."""

    def __init__(self, policy: Policy, normalizers: dict[str, MinMaxNormalizer], config: dict,
                 device: torch.device, dtype: str, compiled: bool = False) -> None:
        self.policy = policy.eval()
        self.normalizers = normalizers
        self.config = config
        self.device = device
        self.dtype = dtype
        self.compiled = compiled
        self.shapes: PolicyShapes = policy.shapes

    @classmethod
    def load(cls, run_dir: str | Path, device: str | None = None, dtype: str = "fp32",
             compile: bool | None = False) -> InferencePolicy:
        """Rebuild the policy from ``config.json`` and its EMA weights from ``model.safetensors``.

        device: ``"cpu"``, ``"cuda"``… (default CUDA if available); dtype: ``"fp32"``, ``"bf16"``, ``"int8"``
        (CPU) or ``"auto"`` (:func:`resolve_dtype`); compile: ``torch.compile`` the U-Net
        (:func:`dfmp.train.networks.unet1d.compile_networks`; None: :func:`resolve_compile`): the first
        prediction then takes seconds to minutes (:meth:`warm_up`), later ones are faster (``bench/train.py``).
        ``dfmp eval`` / ``deploy`` pass :data:`FAST_DTYPE` and :data:`FAST_COMPILE`.
        """
        check_dtype_name(dtype)  # before anything is read
        config = ckpt.load_config(run_dir)
        dev = inference_device(device)
        shapes = PolicyShapes.from_json(config["shapes"])
        policy = make_policy(config["policy"], shapes, config["policy_config"])
        tensors, _ = ckpt.load_weights(Path(run_dir) / ckpt.MODEL_FILE)
        expected = policy.state_dict()
        missing = sorted(set(expected) - set(tensors))
        unexpected = sorted(set(tensors) - set(expected))
        shapes_off = [f"{k} {tuple(tensors[k].shape)} vs {tuple(v.shape)}" for k, v in expected.items()
                      if k in tensors and tensors[k].shape != v.shape]
        if missing or unexpected or shapes_off:
            raise ckpt.CheckpointError(
                f"weights in {str(run_dir)!r} do not match policy {config['policy']!r} built for shapes "
                f"{config['shapes']}: missing {missing[:3]}, unexpected {unexpected[:3]}, "
                f"shape (saved vs built) {shapes_off[:3]}"
            )
        policy.load_state_dict(tensors)
        policy = policy.to(dev).eval()
        dtype, compiled = prepare_for_inference(policy, dev, dtype, compile)
        normalizers = {k: MinMaxNormalizer.from_json(v) for k, v in config["normalizer"].items()}
        return cls(policy, normalizers, config, dev, dtype, compiled)

    @property
    def action_start(self) -> int:
        """Row of the predicted chunk aligned with the latest observation (T_o - 1)."""
        return self.shapes.action_start

    @property
    def ee_dim(self) -> int:
        """Width of the TCP-position input ``ee_xyz`` (3 per arm; 0: the policy does not take it)."""
        return int(self.policy.obs_encoder.ee_dim)

    @property
    def robot(self) -> str | None:
        return self.config.get("robot")

    @property
    def action_space(self) -> str | None:
        return self.config.get("action_space")

    def check_compatible(self, robot: str | None = None, action_dim: int | None = None,
                         action_space: str | None = None, obs_dim: int | None = None,
                         cameras: tuple[str, ...] | None = None) -> None:
        """Raise TrainError naming every given property that differs from the checkpoint's."""
        want = {"robot": robot, "action_dim": action_dim, "action_space": action_space, "obs_dim": obs_dim,
                "cameras": None if cameras is None else tuple(cameras)}
        have = {"robot": self.robot, "action_dim": self.shapes.action_dim, "action_space": self.action_space,
                "obs_dim": self.shapes.obs_dim, "cameras": self.shapes.cameras}
        bad = [f"{k}: checkpoint has {have[k]!r}, asked for {v!r}" for k, v in want.items()
               if v is not None and v != have[k]]
        if bad:
            raise TrainError(f"checkpoint {self.config.get('policy')!r} does not fit: " + "; ".join(bad))

    def obs_tensors(self, obs_window: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """Check and normalize one observation window -> batch-1 obs dict for the policy."""
        s = self.shapes
        state = np.asarray(obs_window.get("state")) if "state" in obs_window else None
        if state is None or state.shape != (s.T_o, s.obs_dim):
            raise TrainError(f"obs_window['state'] must be ({s.T_o}, {s.obs_dim}), got "
                             f"{None if state is None else state.shape}")
        if not np.isfinite(state).all():
            raise TrainError("obs_window['state'] holds NaN or Inf")
        norm = self.normalizers["state"].normalize(state.astype(np.float32))
        obs = {"state": torch.from_numpy(norm)[None].to(self.device)}
        if self.ee_dim:
            ee = np.asarray(obs_window[EE_KEY], dtype=np.float32) if EE_KEY in obs_window else None
            if ee is None or ee.shape != (s.T_o, self.ee_dim):
                raise TrainError(f"obs_window[{EE_KEY!r}] must be ({s.T_o}, {self.ee_dim}): this policy is conditioned on "
                                 f"each arm's TCP position [m] (trained with --tcp), got {None if ee is None else ee.shape}")
            if not np.isfinite(ee).all():
                raise TrainError(f"obs_window[{EE_KEY!r}] holds NaN or Inf")
            obs[EE_KEY] = torch.from_numpy(self.normalizers[EE_KEY].normalize(ee))[None].to(self.device)
        for cam in s.cameras:
            key = f"images/{cam}"
            img = obs_window.get(key)
            want = (s.T_o, *s.image_size, 3)
            if img is None or img.shape != want or img.dtype != np.uint8:
                got = None if img is None else (img.shape, img.dtype)
                raise TrainError(f"obs_window[{key!r}] must be uint8 {want}, got {got}")
            obs[key] = torch.from_numpy(np.ascontiguousarray(img))[None].to(self.device)
        return obs

    @torch.inference_mode()
    def predict(self, obs_window: dict[str, np.ndarray], generator: torch.Generator | None = None,
                **kw) -> np.ndarray:
        """One observation window -> action chunk (T_p, D_a) float32 in robot units.

        ``kw`` goes to the policy's sampler (e.g. ``steps=``; DFMP also ``prefix=``).
        """
        obs = self.obs_tensors(obs_window)
        action = self.policy.predict_normalized(obs, generator=generator, **kw)[0]
        return self.normalizers["action"].unnormalize(action.float().cpu().numpy())

    @property
    def supports_prefix(self) -> bool:
        """Whether this policy can continue a plan (:attr:`Policy.SUPPORTS_PREFIX`; DFMP can)."""
        return bool(getattr(self.policy, "supports_prefix", self.policy.SUPPORTS_PREFIX))

    @property
    def prefix_by_default(self) -> bool:
        """Whether ``--switch auto`` continues plans with this policy (:attr:`Policy.PREFIX_BY_DEFAULT`)."""
        return bool(self.policy.PREFIX_BY_DEFAULT)

    def prefix(self, actions: np.ndarray, known_steps: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The sampler prefix (``predict(..., prefix=...)``) that continues ``actions`` (T_p, D_a) in robot
        units over the first ``known_steps`` steps: normalized, then :meth:`Policy.prefix_from_actions`
        (DFMP: tokens (1, K) and their clamp mask (1, K)). A policy without prefix support raises TrainError."""
        norm = self.normalizers["action"].normalize(np.asarray(actions, dtype=np.float32))
        t = torch.from_numpy(np.ascontiguousarray(norm))[None].to(self.device)
        return self.policy.prefix_from_actions(t, int(known_steps))

    def set_sampling(self, options: dict) -> None:
        """Change inference-only settings of the loaded policy (its class's ``SAMPLING_KEYS``, e.g. DFMP's
        ``samples``, ``temperature``); other keys and bad values raise TrainError naming what is allowed."""
        check_finite_settings(options)
        policy = self.policy
        allowed = sorted(policy.SAMPLING_KEYS)
        bad = sorted(set(options) - set(allowed))
        if bad:
            raise TrainError(f"{bad} cannot be changed on a trained {self.config.get('policy')!r} checkpoint; "
                             f"sampling settings: {allowed or 'none'}")
        try:
            policy.check_config({**policy.config, **options})
        except (TypeError, ValueError) as e:
            raise TrainError(f"bad sampling setting in {options}: {e}") from None
        policy.config.update(options)

    def features(self, joints_per_arm: tuple[int, ...] | None = None) -> tuple[ckpt.ObservationFeature, ...]:
        """The named observation features (saved at train time; derived from ``joints_per_arm`` for older runs)."""
        return ckpt.observation_features(self.config, joints_per_arm)

    def neutral_state(self) -> np.ndarray:
        """(D_o,) the middle of every state feature's training range (robot units): a valid observation."""
        norm = self.normalizers["state"]
        return ((norm.min + norm.max) / 2).cpu().numpy()

    def warm_up(self, runs: int = 2) -> float:
        """``runs`` predictions on the neutral observation (zero images) with the current sampling settings
        (``samples`` sets the network's batch, which a compiled U-Net is specialized to): compiles, and fills
        the allocator, before the first real observation. Call it after :meth:`set_sampling`; before any
        MuJoCo EGL context exists in the process (the compiler stack must be imported first). Returns the
        time taken [s]."""
        import time

        t0 = time.perf_counter()
        s = self.shapes
        window = {"state": np.tile(self.neutral_state(), (s.T_o, 1)).astype(np.float32)}
        if self.ee_dim:
            ee = self.normalizers[EE_KEY]
            window[EE_KEY] = np.tile(((ee.min + ee.max) / 2).cpu().numpy(), (s.T_o, 1)).astype(np.float32)
        for cam in s.cameras:
            window[f"images/{cam}"] = np.zeros((s.T_o, *s.image_size, 3), np.uint8)
        for i in range(runs):
            self.predict(window, torch.Generator(device="cpu").manual_seed(i))
        return time.perf_counter() - t0

    @torch.inference_mode()
    def predict_batch(self, obs: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                      **kw) -> np.ndarray:
        """Batched normalized obs dict (as from :meth:`obs_tensors`, B ≥ 1) -> (B, T_p, D_a) robot units."""
        action = self.policy.predict_normalized(obs, generator=generator, **kw)
        return self.normalizers["action"].unnormalize(action.float().cpu().numpy())
