"""The training loop: AdamW, cosine schedule with warm-up, EMA, gradient clipping, checkpoints.

One call, :func:`train`, takes a :class:`TrainConfig` and writes a run folder (see
:mod:`dfmp.train.checkpoint`) plus ``metrics.jsonl`` (one JSON row per log interval, validation rows
with ``val_loss`` and ``val_action_mse``) and ``loss.png``. ``resume=True`` continues a run from its
last checkpoint with the same batches, noise and schedule, so the loss curve continues unchanged.
``minutes`` trains for a wall-clock budget instead of a step count (:mod:`dfmp.train.budget`).

Mixed precision (bf16 autocast) is used on CUDA only: on this CPU fp32 is faster. Under ``torchrun``
(``WORLD_SIZE`` > 1) the policy is wrapped in DistributedDataParallel (NCCL on GPU, gloo on CPU);
rank 0 writes the run folder.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dfmp.lock import WriterLock
from dfmp.train import checkpoint as ckpt
from dfmp.train.budget import StepBudget
from dfmp.train.data.dataset import SequenceDataset
from dfmp.train.data.normalizer import MinMaxNormalizer
from dfmp.train.errors import TrainError
from dfmp.train.policies import POLICIES, make_policy
from dfmp.train.policies.base import Policy, PolicyShapes
from dfmp.train.presets import Preset, get_preset

METRICS_FILE = "metrics.jsonl"
PLOT_FILE = "loss.png"
FIT_LIMIT = 20_000
"""At most this many action windows are given to ``Policy.fit`` (tokenizer fitting)."""
MAX_BATCH_SIZE = 8192
"""Largest ``batch_size`` accepted: refused before anything is allocated (the paper uses 64-256)."""
MAX_VOCAB = 65_536
"""Largest tokenizer vocabulary accepted (the paper's sweep ends at 1024; one logit table is V wide)."""
DEVICE_TYPES = ("cpu", "cuda", "mps")
DEFAULT_PRESET = "cpu_small"
_clock = time.perf_counter
"""The trainer's clock [s] (a test drives a budget run with a fake one)."""
UNPLANNED_STEPS = 10**12
"""A budget run's total before its first rate estimate (the warm-up does not depend on it)."""


def _check_range(name: str, value: float | int | None, low: float, high: float, unit: str = "") -> None:
    """Raise TrainError unless ``value`` is None or a finite number in [low, high]."""
    if value is None:
        return
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not low <= value <= high:
        hi = "" if math.isinf(high) else f" and <= {high:g}"
        raise TrainError(f"{name} must be a finite number >= {low:g}{hi}{unit}, got {value!r}")


def check_settings(settings: dict, flag: str = "--set") -> None:
    """Raise TrainError for a non-finite number anywhere in ``settings`` (NaN would be written into config.json)."""
    def walk(value: object, where: str) -> None:
        if isinstance(value, float) and not math.isfinite(value):
            raise TrainError(f"{flag} {where}={value!r}: settings must be finite numbers")
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{where}.{k}" if where else str(k))
        elif isinstance(value, list | tuple):
            for i, v in enumerate(value):
                walk(v, f"{where}[{i}]")

    walk(settings, "")


def check_device(device: str | None) -> None:
    """Raise TrainError unless ``device`` is None or a torch device string of a type dfmp trains on."""
    if device is None:
        return
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        dev = None
    if dev is None or dev.type not in DEVICE_TYPES:
        raise TrainError(f"--device must be cpu, cuda, cuda:N or mps, got {device!r}")


@dataclass(frozen=True)
class TrainConfig:
    """What to train. ``None`` fields take the preset's value.

    dataset: zarr replay store; out: run folder; policy: registered name; preset: name in
    :data:`dfmp.train.presets.PRESETS`; policy_overrides: extra keys merged into the policy config;
    device: ``"cpu"``, ``"cuda"``, … (default: CUDA if available); val_fraction: share of episodes.
    """

    dataset: str
    out: str
    policy: str | None = None
    preset: str | None = None
    """Preset name (default ``cpu_small``; with ``resume``, the run's)."""
    tokenizer: str | None = None
    vocab: int | None = None
    steps: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    device: str | None = None
    seed: int = 0
    val_fraction: float = 0.1
    resume: bool = False
    checkpoint_every: int | None = None
    val_every: int | None = None
    log_every: int | None = None
    cameras: tuple[str, ...] | None = None
    obs_noise: float | None = None
    policy_overrides: dict = field(default_factory=dict)
    progress: bool = True
    until: int | None = None
    """Stop (with a checkpoint) once this step is reached, keeping the schedule of ``steps``: lets a
    long run be trained in slices with ``resume``."""
    minutes: float | None = None
    """Wall-clock budget [min] from the call to the last step, instead of ``steps``: the measured step rate plans
    the total, re-planned after every step (:mod:`dfmp.train.budget`), so the cosine schedule ends at the budget;
    the run ends when the time is up. Not with ``steps``, ``until`` or ``resume``;
    one process only."""
    privileged: bool = False
    """Camera runs: also condition on the sim's object state (``data/object_state``), which no real
    robot has. By default a camera run sees its cameras and proprioception only; a run without
    cameras always takes the object state (see :mod:`dfmp.train.data.dataset`)."""
    tcp: bool = False
    """Also condition on each arm's TCP position (the store's ``data/ee_pose`` xyz; at inference the deploy layer
    computes it from the observed joints): the policy's ``obs_encoder.ee_dim`` (with ``resume``, the run's)."""

    def __post_init__(self) -> None:
        """Refuse every out-of-range value before a folder is created or a tensor allocated."""
        if self.lr is not None and not (isinstance(self.lr, int | float) and math.isfinite(self.lr) and self.lr > 0):
            raise TrainError(f"--lr must be a finite learning rate > 0 (e.g. 1e-4), got {self.lr!r}")
        _check_range("--batch-size", self.batch_size, 1, MAX_BATCH_SIZE)
        _check_range("--vocab", self.vocab, 2, MAX_VOCAB)
        _check_range("--steps", self.steps, 0, math.inf)
        _check_range("--until", self.until, 1, math.inf)
        if self.minutes is not None:
            if not (isinstance(self.minutes, int | float) and math.isfinite(self.minutes) and self.minutes > 0):
                raise TrainError(f"--minutes is a wall-clock budget in minutes, a finite number > 0, got {self.minutes!r}")
            clash = [flag for flag, v in (("--steps", self.steps), ("--until", self.until)) if v is not None]
            clash += ["--resume"] if self.resume else []
            if clash:
                raise TrainError(f"--minutes plans the run's steps from its measured step rate, so it cannot be "
                                 f"combined with {', '.join(clash)}: pass --steps for a fixed length, or --minutes "
                                 "for a fresh run (a budget run is resumed to its planned steps with --resume alone)")
        for name, every in (("--checkpoint-every", self.checkpoint_every), ("val_every", self.val_every),
                            ("log_every", self.log_every)):
            _check_range(name, every, 1, math.inf, " steps")
        if not (math.isfinite(self.val_fraction) and 0 <= self.val_fraction < 1):
            raise TrainError(f"--val-fraction is a share of episodes in [0, 1), got {self.val_fraction!r}")
        if self.obs_noise is not None and not (math.isfinite(self.obs_noise) and 0 <= self.obs_noise < 1):
            raise TrainError(f"--obs-noise is a std in normalized [-1, 1] units and must be in [0, 1), got {self.obs_noise!r}")
        check_device(self.device)
        check_settings(self.policy_overrides, "--set")
        if self.preset is not None:
            get_preset(self.preset)  # an unknown name lists the table

    def resolved_preset(self) -> Preset:
        return get_preset(self.preset or DEFAULT_PRESET).with_overrides(
            tokenizer=self.tokenizer,
            vocab=self.vocab,
            steps=self.steps,
            batch_size=self.batch_size,
            lr=self.lr,
            checkpoint_every=self.checkpoint_every,
            val_every=self.val_every,
            log_every=self.log_every,
            cameras=self.cameras,
            obs_noise=self.obs_noise,
        )


@dataclass(frozen=True)
class TrainResult:
    """What a run did: folder, steps reached, last logged training loss, last validation row."""

    run_dir: Path
    step: int
    loss: float
    val: dict | None
    seconds: float
    interrupted: bool = False
    """True when Ctrl-C stopped the run early (its checkpoint is at ``step``)."""
    planned_steps: int | None = None
    """A ``minutes`` run: its planned total when it stopped (the config's ``steps``; ``step`` unless interrupted)."""


class Ema:
    """EMA of a policy's weights (Diffusion Policy's schedule): decay = 1 - (1 + step)^-power, ≤ 0.9999."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay, self.step = power, max_decay, 0

    def decay(self) -> float:
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + self.step) ** -self.power))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        for ema_t, t in zip(self.model.state_dict().values(), model.state_dict().values(), strict=True):
            if ema_t.dtype.is_floating_point:
                ema_t.mul_(d).add_(t.detach(), alpha=1.0 - d)
            else:
                ema_t.copy_(t)
        self.step += 1


FUSED_DEVICES = ("cpu", "cuda")
"""Devices whose AdamW runs fused (one kernel over all tensors, the same update): on this 2-core CPU a
cup_stack training step took 59 instead of 64 ms (DFMP) and 41 instead of 45 ms (flow), medians of 8 × 20
interleaved steps in one process."""


def make_optimizer(params, lr: float, weight_decay: float, device: torch.device) -> torch.optim.AdamW:
    """The training optimizer: AdamW with Diffusion Policy's betas (0.95, 0.999), fused on :data:`FUSED_DEVICES`.

    A run resumed from a checkpoint keeps the implementation it was saved with (``load_state_dict`` restores the
    saved parameter group, ``fused`` included), so its updates continue unchanged."""
    return torch.optim.AdamW(params, lr=lr, betas=(0.95, 0.999), weight_decay=weight_decay,
                             fused=True if device.type in FUSED_DEVICES else None)


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / max(1, warmup)
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def preset_policy_config(policy: str, preset: Preset, overrides: dict | None = None, aux_dim: int = 0) -> dict:
    """Policy config from a preset: the U-Net, the state encoder, and flow steps, tokenizer and the preset's
    ``policy_options`` where the policy reads them;
    ``aux_dim``: the dataset's auxiliary object-state width (see ``Preset.aux_object``)."""
    cls = POLICIES.get(policy)  # an unknown name raises TrainError listing the known ones
    offered = {"flow_steps": preset.flow_steps, "tokenizer": preset.tokenizer, "vocab_size": preset.vocab,
               **dict(preset.policy_options)}
    keys = cls.CONFIG_KEYS
    config = {"unet": preset.unet_config(), **{k: v for k, v in offered.items() if keys is None or k in keys}}
    encoder = preset.obs_encoder_config(aux_dim)
    if encoder:
        config["obs_encoder"] = encoder
    return {**config, **(overrides or {})}


def _dist_info() -> tuple[int, int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def _device(requested: str | None, local_rank: int) -> torch.device:
    if requested is None:
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(requested)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise TrainError("device 'cuda' requested but no CUDA device is available; use --device cpu")
        if dev.index is None:
            dev = torch.device("cuda", local_rank)
    return dev


def _tokenizer_config(policy: Policy) -> dict | None:
    tok = getattr(policy, "tokenizer", None)
    return tok.config() if tok is not None and hasattr(tok, "config") else None


def _rng_bytes(gen: torch.Generator | None = None) -> torch.Tensor:
    return (gen.get_state() if gen is not None else torch.get_rng_state()).clone()


def _ee_dim(policy_config: dict) -> int:
    """The TCP-position input width a saved ``policy_config`` was built with (``obs_encoder.ee_dim``; 0: none)."""
    return int(policy_config.get("obs_encoder", {}).get("ee_dim", 0))


class _Run:
    """State of one training run (kept out of the public API: call :func:`train`)."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.rank, self.world, local = _dist_info()
        self.main = self.rank == 0
        if self.world > 1 and not torch.distributed.is_initialized():
            backend = "nccl" if (cfg.device or "").startswith("cuda") or (
                cfg.device is None and torch.cuda.is_available()) else "gloo"
            torch.distributed.init_process_group(backend=backend)
        self.device = _device(cfg.device, local)
        self.run_dir = Path(cfg.out)
        saved = ckpt.load_config(self.run_dir) if cfg.resume else None
        if saved is None and (self.run_dir / ckpt.CONFIG_FILE).exists() and self.main:
            raise TrainError(f"{str(self.run_dir)!r} already holds a run; pass --resume or choose another --out")
        if saved is not None:
            self._check_resume_matches(saved)
            self.preset = Preset.from_json(saved["train"]["preset"]).with_overrides(steps=cfg.steps)
            if self.preset.steps == UNPLANNED_STEPS:
                raise TrainError(f"the --minutes run in {str(self.run_dir)!r} stopped before it had measured its step "
                                 "rate, so it has no planned length: start it again, or pass --steps N to resume it")
            norms = {k: MinMaxNormalizer.from_json(v) for k, v in saved["normalizer"].items()}
            self.policy_name, seed, val_fraction = saved["policy"], saved["train"]["seed"], saved["train"]["val_fraction"]
            self.preset_name = saved["train"].get("preset_name")
            self.minutes = saved["train"].get("minutes")
            # runs saved before the flag trained on the whole data/state
            privileged = bool(saved["train"].get("privileged", True))
            tcp = _ee_dim(saved["policy_config"]) > 0
        else:
            self.preset, norms = cfg.resolved_preset(), None
            if cfg.minutes is not None:
                self.preset = self.preset.with_overrides(steps=UNPLANNED_STEPS)
            self.preset_name = cfg.preset or DEFAULT_PRESET
            self.minutes = cfg.minutes
            self.policy_name, seed, val_fraction = cfg.policy or "dfmp", cfg.seed, cfg.val_fraction
            privileged = cfg.privileged
            tcp = cfg.tcp
        p = self.preset
        self.seed, self.val_fraction = seed, val_fraction
        self.data = SequenceDataset(cfg.dataset, p.T_o, p.T_p, p.T_a, p.cameras, val_fraction, seed, norms,
                                    privileged=privileged, aux_object=bool(p.cameras) and p.aux_object > 0, tcp=tcp)
        self.shapes = PolicyShapes(self.data.obs_dim, self.data.action_dim, p.T_o, p.T_p, p.T_a,
                                   p.cameras, tuple(self.data.image_size))
        torch.manual_seed(seed)
        if saved is not None:
            policy_config = saved["policy_config"]
        else:
            policy_config = preset_policy_config(self.policy_name, p, cfg.policy_overrides, self.data.aux_dim)
            enc = dict(policy_config.get("obs_encoder", {}))
            if "ee_dim" in enc:
                raise TrainError("obs_encoder.ee_dim is set by --tcp (from the dataset's arms), not by --set")
            if self.data.ee_dim:
                policy_config["obs_encoder"] = {**enc, "ee_dim": self.data.ee_dim}
        vocab = policy_config.get("vocab_size")
        if isinstance(vocab, int | float) and not 2 <= vocab <= MAX_VOCAB:
            raise TrainError(f"vocab_size must be >= 2 and <= {MAX_VOCAB}, got {vocab!r}")
        try:
            self.policy = make_policy(self.policy_name, self.shapes, policy_config).to(self.device)
        except (TypeError, ValueError, KeyError) as exc:  # e.g. --set temperature=abc reaches float()
            raise TrainError(f"bad {self.policy_name} setting in {cfg.policy_overrides or policy_config}: {exc}") from None
        if saved is None:
            self.policy.fit(self.data.train.action_chunks(limit=FIT_LIMIT, seed=seed))
        self.ema = Ema(self.policy, p.ema_power)
        self.opt = make_optimizer(self.policy.parameters(), p.lr, p.weight_decay, self.device)
        self.sched = torch.optim.lr_scheduler.LambdaLR(  # reads self.preset: a budget run sets its steps late
            self.opt, lambda s: lr_factor(s, self.preset.warmup_steps, self.preset.steps))
        self.batch_gen = torch.Generator().manual_seed(seed * 1000 + self.rank)
        self.step = 0
        if saved is not None:
            self._restore()
        self.saved_step = self.step
        """Step of the last checkpoint this run wrote or resumed from."""
        self.model: nn.Module = self.policy
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = nn.parallel.DistributedDataParallel(self.policy, device_ids=ids,
                                                             find_unused_parameters=True)

    # ---- checkpoints -------------------------------------------------------------------------
    def _check_resume_matches(self, saved: dict) -> None:
        """--resume continues the saved run as it was: an explicitly different policy, tokenizer or
        vocabulary would silently be ignored, so it is refused."""
        cfg, want = self.cfg, saved.get("policy_config", {})
        asked = {"policy": (cfg.policy, saved["policy"]), "tokenizer": (cfg.tokenizer, want.get("tokenizer")),
                 "vocab": (cfg.vocab, want.get("vocab_size"))}
        bad = [f"--{k} {a!r} (the run has {h!r})" for k, (a, h) in asked.items() if a is not None and h is not None and a != h]
        saved_set = {**want, "obs_encoder": {k: v for k, v in want.get("obs_encoder", {}).items() if k != "ee_dim"}}
        bad += [f"--set {k}={v!r} (the run has {saved_set.get(k)!r})" for k, v in cfg.policy_overrides.items()
                if saved_set.get(k) != v]  # obs_encoder.ee_dim is --tcp's, not --set's
        if cfg.tcp and not _ee_dim(want):
            bad.append("--tcp (the run was trained without TCP positions)")
        train = saved.get("train", {})
        if cfg.preset is not None:
            had = train.get("preset_name")
            if had is None:  # runs saved before the name was kept: compare the architecture it fixes
                arch = ("T_o", "T_p", "T_a", "down_dims", "kernel_size", "n_groups", "step_embed_dim")
                mine = asdict(get_preset(cfg.preset))
                if any((list(mine[k]) if isinstance(mine[k], tuple) else mine[k]) != train["preset"].get(k) for k in arch):
                    bad.append(f"--preset {cfg.preset!r} (the run was trained with another)")
            elif had != cfg.preset:
                bad.append(f"--preset {cfg.preset!r} (the run has {had!r})")
        fixed = {"batch-size": (cfg.batch_size, "batch_size"), "lr": (cfg.lr, "lr"),
                 "obs-noise": (cfg.obs_noise, "obs_noise"), "checkpoint-every": (cfg.checkpoint_every, "checkpoint_every")}
        bad += [f"--{flag} {a!r} (the run has {train['preset'].get(k)!r})" for flag, (a, k) in fixed.items()
                if a is not None and train.get("preset", {}).get(k) not in (None, a)]
        if cfg.cameras is not None and list(cfg.cameras) != list(train.get("preset", {}).get("cameras", [])):
            bad.append(f"--camera {list(cfg.cameras)} (the run has {train.get('preset', {}).get('cameras')})")
        if bad:
            raise TrainError(f"--resume continues the run in {str(self.run_dir)!r} as it was saved, but you asked for "
                             f"{', '.join(bad)}; drop those options or train into another --out")

    def _features_json(self, attrs: dict) -> dict:
        """``{"features": [...]}`` when the dataset says its robot's layout (``joint_names``, ``n_arms``, as
        ``dfmp collect`` writes); else {} (deploy then derives them from the robot's spec)."""
        names, n_arms = attrs.get("joint_names"), attrs.get("n_arms")
        if not names or not n_arms or len(names) % int(n_arms):
            return {}
        per_arm = [len(names) // int(n_arms)] * int(n_arms)
        return {"features": ckpt.features_json(ckpt.derive_features(self.shapes.to_json(), per_arm))}

    def _config_json(self) -> dict:
        attrs = self.data.attrs
        return {
            "policy": self.policy_name,
            "policy_config": self.policy.checkpoint_config(),
            "tokenizer": _tokenizer_config(self.policy),
            "shapes": self.shapes.to_json(),
            **self._features_json(attrs),
            "normalizer": {k: v.to_json() for k, v in self.data.normalizers.items()},
            "robot": attrs.get("robot"),
            "task": attrs.get("task"),
            "action_space": attrs.get("action_space"),
            "control_hz": attrs.get("control_hz"),
            "dataset": str(self.cfg.dataset),
            "step": self.step,
            "train": {"preset": asdict(self.preset), "preset_name": self.preset_name, "seed": self.seed, "val_fraction": self.val_fraction,
                      "privileged": self.data.privileged, "minutes": self.minutes,
                      "world_size": self.world, "device": str(self.device)},
        }

    def save(self) -> None:
        if not self.main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        ckpt.save_weights(self.run_dir / ckpt.MODEL_FILE, self.ema.model.state_dict())
        opt_t, opt_meta = ckpt.optimizer_tensors(self.opt)
        tensors = {f"model.{k}": v for k, v in self.policy.state_dict().items()}
        tensors.update({f"ema.{k}": v for k, v in self.ema.model.state_dict().items()})
        tensors.update(opt_t)
        tensors["rng.torch"] = _rng_bytes()
        tensors["rng.batch"] = _rng_bytes(self.batch_gen)
        if self.device.type == "cuda":
            tensors["rng.cuda"] = torch.cuda.get_rng_state(self.device)
        meta = {"step": self.step, "ema_step": self.ema.step, "optimizer": opt_meta,
                "scheduler": self.sched.state_dict()}
        ckpt.save_weights(self.run_dir / ckpt.TRAIN_STATE_FILE, tensors, meta)
        ckpt.save_config(self.run_dir, self._config_json())
        self.saved_step = self.step

    def _restore(self) -> None:
        tensors, meta = ckpt.load_weights(self.run_dir / ckpt.TRAIN_STATE_FILE)

        def part(prefix: str) -> dict:
            return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}

        self.policy.load_state_dict(part("model."))
        self.ema.model.load_state_dict(part("ema."))
        self.ema.step = int(meta["ema_step"])
        ckpt.load_optimizer(self.opt, tensors, meta["optimizer"])
        self.sched.load_state_dict(meta["scheduler"])
        self.step = int(meta["step"])
        if self.rank == 0:
            torch.set_rng_state(tensors["rng.torch"])
            self.batch_gen.set_state(tensors["rng.batch"])
            if "rng.cuda" in tensors and self.device.type == "cuda":
                torch.cuda.set_rng_state(tensors["rng.cuda"], self.device)
        else:
            torch.manual_seed(self.seed * 1000 + self.rank + self.step)
            self.batch_gen.manual_seed(self.seed * 7919 + self.rank + self.step)
        metrics = self.run_dir / METRICS_FILE
        if self.main and metrics.exists():
            rows = [r for r in metrics.read_text().splitlines() if r and json.loads(r)["step"] <= self.step]
            metrics.write_text("".join(r + "\n" for r in rows))

    # ---- one step, validation ----------------------------------------------------------------
    def _autocast(self):
        if self.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def train_step(self) -> float:
        self.policy.train()
        obs, action = self.data.train.random_batch(self.preset.batch_size, self.batch_gen, self.device)
        if self.preset.obs_noise > 0:
            obs["state"] = obs["state"] + self.preset.obs_noise * torch.randn_like(obs["state"])
        with self._autocast():
            loss = self.model(obs, action)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.preset.grad_clip > 0:
            nn.utils.clip_grad_norm_(self.policy.parameters(), self.preset.grad_clip)
        self.opt.step()
        self.sched.step()
        self.ema.update(self.policy)
        self.step += 1
        return float(loss.detach())

    @torch.no_grad()
    def validate(self, batches: int = 4, batch_size: int = 64) -> dict | None:
        split = self.data.val if len(self.data.val) else None
        if split is None:
            return None
        devices = [self.device] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(12345)
            gen = torch.Generator().manual_seed(12345)
            model = self.ema.model
            losses, errors = [], []
            for i in range(batches):
                obs, action = split.random_batch(min(batch_size, len(split)), gen, self.device)
                with self._autocast():
                    losses.append(float(model.compute_loss(obs, action)))
                if i == 0:  # sampling costs up to 100 network passes (DDPM): one batch for the action error
                    pred = model.predict_normalized(obs)
                    errors.append(float(((pred - action.float()) ** 2).mean()))
        return {"step": self.step, "val_loss": float(np.mean(losses)), "val_action_mse": float(np.mean(errors))}

    # ---- outputs --------------------------------------------------------------------------------
    def log(self, row: dict) -> None:
        if self.main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            with open(self.run_dir / METRICS_FILE, "a") as f:
                f.write(json.dumps(row) + "\n")

    def plot(self) -> None:
        if self.main:
            plot_metrics(self.run_dir / METRICS_FILE, self.run_dir / PLOT_FILE)

    def ddp_in_sync(self) -> bool:
        """All ranks hold identical parameters (checked with an all-gather of a checksum)."""
        if self.world == 1:
            return True
        total = torch.stack([p.detach().double().sum() for p in self.policy.parameters()]).sum().reshape(1)
        gathered = [torch.zeros_like(total) for _ in range(self.world)]
        torch.distributed.all_gather(gathered, total)
        return bool(all(torch.allclose(g, gathered[0], rtol=0, atol=1e-9) for g in gathered))


def plot_metrics(metrics_path: Path, out_png: Path) -> None:
    """Training loss (and validation loss where present) against step, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(r) for r in Path(metrics_path).read_text().splitlines() if r] if metrics_path.exists() else []
    train_rows = [r for r in rows if "loss" in r]
    val_rows = [r for r in rows if "val_loss" in r]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.plot([r["step"] for r in train_rows], [r["loss"] for r in train_rows], label="train loss")
    if val_rows:
        ax.plot([r["step"] for r in val_rows], [r["val_loss"] for r in val_rows], "o-", label="val loss")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    if train_rows and min(r["loss"] for r in train_rows) > 0:
        ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


def _progress(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]:.4f}  lr {task.fields[lr]:.2e}  {task.fields[its]:.1f} it/s"),
        TimeRemainingColumn(), disable=not enabled, transient=False,
    )


def check_out(out: str | Path, dataset: str | Path) -> None:
    """Raise TrainError unless ``out`` can be a run folder: not a file, not inside the dataset, writable."""
    out_p, data_p = Path(out).absolute(), Path(dataset).absolute()
    if out_p.exists() and not out_p.is_dir():
        raise TrainError(f"--out {str(out)!r} is a file; a run folder is a directory: choose another --out")
    if out_p == data_p or data_p in out_p.parents:
        raise TrainError(f"--out {str(out)!r} lies inside the dataset {str(dataset)!r}: a run folder there would "
                         "become part of the store; choose a folder outside it")
    base = next(p for p in (out_p, *out_p.parents) if p.exists())
    if not base.is_dir() or not os.access(base, os.W_OK | os.X_OK):
        raise TrainError(f"cannot create the run folder {str(out)!r}: {str(base)!r} is not writable; choose another --out")


class _StopOnSigint:
    """While active (main thread, one process), the first Ctrl-C (SIGINT) asks the loop to stop after the
    current step, so the run saves a checkpoint at the interrupt; a second Ctrl-C interrupts at once."""

    def __init__(self, enabled: bool) -> None:
        import threading

        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.requested = False
        self._old = None

    def _handle(self, signum, frame) -> None:
        import signal

        self.requested = True
        signal.signal(signal.SIGINT, self._old or signal.default_int_handler)

    def __enter__(self) -> _StopOnSigint:
        if self.enabled:
            import signal

            self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            import signal

            signal.signal(signal.SIGINT, self._old or signal.default_int_handler)


def _remove_fresh_run(run_dir: Path, existed: bool) -> None:
    """Delete what a failed fresh run wrote, so the folder does not block the next try with the same --out."""
    for name in (ckpt.CONFIG_FILE, ckpt.MODEL_FILE, ckpt.TRAIN_STATE_FILE, METRICS_FILE, PLOT_FILE):
        for f in (run_dir / name, run_dir / (name + ".tmp")):
            with contextlib.suppress(FileNotFoundError):
                f.unlink()
    if not existed:
        with contextlib.suppress(OSError):
            run_dir.rmdir()


def train(cfg: TrainConfig) -> TrainResult:
    """Train (or resume) a run as configured; returns a :class:`TrainResult`. Raises TrainError.

    Ctrl-C (SIGINT) in a single-process run stops after the current step and saves a checkpoint there
    (``TrainResult.interrupted``); continue with ``resume=True``. A fresh run that fails before its first
    checkpoint past step 0 removes what it wrote, so the same ``out`` can be used again.

    Holds the run folder's writer lock throughout (rank 0): a second ``dfmp train --out`` on the
    same folder is refused with a message naming this one.
    """
    check_out(cfg.out, cfg.dataset)
    lock = WriterLock(cfg.out, "run folder") if _dist_info()[0] == 0 else contextlib.nullcontext()
    with lock:
        return _train(cfg)


def _train(cfg: TrainConfig) -> TrainResult:
    t0 = _clock()
    run_dir = Path(cfg.out)
    dir_existed = run_dir.exists()
    held_files = dir_existed and any(run_dir.iterdir())
    fresh = not (cfg.resume and (run_dir / ckpt.CONFIG_FILE).exists())
    if fresh and cfg.steps == 0:
        raise TrainError("--steps 0 trains nothing: a fresh run needs --steps >= 1")
    run: _Run | None = None
    try:
        run = _Run(cfg)
        return _train_loop(run, cfg, t0)
    except BaseException as exc:
        if fresh and not held_files and (run is None or run.saved_step == 0) and _dist_info()[0] == 0:
            _remove_fresh_run(run_dir, existed=dir_existed)
        if isinstance(exc, torch.OutOfMemoryError):
            size = run.preset.batch_size if run is not None else cfg.batch_size
            raise TrainError(f"out of memory on {run.device if run else cfg.device} at batch size {size}: "
                             "lower --batch-size (or use a smaller --preset)") from None
        raise


def _train_loop(run: _Run, cfg: TrainConfig, t0: float) -> TrainResult:
    p = run.preset
    if run.step >= p.steps:
        raise TrainError(f"run {str(run.run_dir)!r} is already at step {run.step} >= --steps {p.steps}; "
                         "pass a larger --steps to continue it")
    stop = p.steps if cfg.until is None else min(p.steps, cfg.until)
    if stop <= run.step:
        raise TrainError(f"until={cfg.until} is not past the run's step {run.step}")
    budget = None
    if cfg.minutes is not None:
        if run.world > 1:
            raise TrainError("--minutes plans the steps from one process's step rate; under torchrun pass --steps")
        budget = StepBudget(cfg.minutes * 60.0, t0)
    if run.step == 0:
        run.save()  # the config exists from the start; a crash before the first checkpoint still names the run
    window: list[float] = []
    last_loss, last_val, tick, tick_step = float("nan"), None, time.perf_counter(), run.step
    with _progress(cfg.progress and run.main) as bar, _StopOnSigint(run.world == 1) as sigint:
        task = bar.add_task("train", total=None if budget else p.steps, completed=run.step, loss=0.0, lr=0.0, its=0.0)
        while run.step < stop:
            window.append(run.train_step())
            if budget is not None:
                now = _clock()
                was_measured = budget.measured
                planned = budget.update(run.step, now)
                if planned is not None and planned != run.preset.steps:
                    run.preset = run.preset.with_overrides(steps=planned)
                    stop = planned
                    bar.update(task, total=planned)
                if budget.measured and not was_measured:  # the plan in the metrics, for a run without a progress bar
                    run.log({"step": run.step, "planned_steps": planned, "budget_minutes": cfg.minutes})
            last = run.step >= stop or sigint.requested
            if run.step % p.log_every == 0 or last:
                now = time.perf_counter()
                its = (run.step - tick_step) / max(now - tick, 1e-9)
                last_loss = float(np.mean(window))
                lr = run.opt.param_groups[0]["lr"]
                run.log({"step": run.step, "loss": last_loss, "lr": lr, "it_s": its})
                bar.update(task, completed=run.step, loss=last_loss, lr=lr, its=its)
                window, tick, tick_step = [], now, run.step
            if sigint.requested:
                break
            if run.step % p.val_every == 0 or last:
                last_val = run.validate()
                if last_val is not None:
                    run.log(last_val)
            if run.step % p.checkpoint_every == 0 or last:
                run.save()
                run.plot()
    planned = None
    if budget is not None:
        if budget.planned is None:  # stopped before the first estimate: the run's length is what it did
            run.preset = run.preset.with_overrides(steps=run.step)
        planned = run.preset.steps
    if sigint.requested:
        if run.saved_step != run.step:
            run.save()
            run.plot()
        run.log({"step": run.step, "interrupted": True})
        return TrainResult(run.run_dir, run.step, last_loss, last_val, _clock() - t0, interrupted=True,
                           planned_steps=planned)
    in_sync = run.ddp_in_sync()
    run.log({"step": run.step, "done": True, "world_size": run.world, "ddp_in_sync": in_sync,
             **({"planned_steps": planned} if planned is not None else {})})
    if run.world > 1:
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    return TrainResult(run.run_dir, run.step, last_loss, last_val, _clock() - t0, planned_steps=planned)
