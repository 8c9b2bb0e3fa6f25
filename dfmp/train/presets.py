"""Task presets in one table: window sizes, network size and optimisation defaults.

``paper`` is the seed paper's Table 3 (T_o=2, T_p=16, T_a=8, 10 flow steps, EMA power 0.75, AdamW
lr 1e-4, weight decay 1e-6, U-Net [256, 512, 1024], kernel 5, step embedding 256). ``cpu_small``
is a network small enough to train and run on a laptop CPU (tests, demos); the sim tasks use the
paper's windows.

Camera presets: ``vision_paper`` is the paper's visuomotor configuration (ResNet-18 with GroupNorm
and a spatial-softmax head per camera, front + wrist at 96×96, random crop to 84×84, for a GPU);
``vision_cpu`` trains on a 2-core CPU: the small U-Net and a three-layer CNN with spatial softmax
per camera at 64×64 (``python -m dfmp.bench train`` times one step of each).

``cup_stack`` is the bimanual state task's measured configuration on a 2-core CPU (BENCHMARKS.md section 10):
``cpu_small`` with an MLP state encoder [256, 256], lr 2e-3, DFMP's cross-entropy loss with labels smoothed over
one bin, and one chunk every 12 ticks (T_a = 12: re-planning every 8 redraws the arms' order and deadlocks them).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from dfmp.train.errors import TrainError


@dataclass(frozen=True)
class Preset:
    """Defaults for one task; every field can be overridden on the command line.

    Window sizes in steps; lr per step of AdamW; warmup_steps and steps in optimizer steps;
    ``obs_noise``: std of Gaussian noise added to the normalized state observation ([-1, 1] units) of
    every training batch (0 = none), a smoothness prior for low-data runs.

    Cameras: ``backbone`` per camera (``resnet18`` or ``small_cnn``, see
    :mod:`dfmp.train.networks.obs_encoder`), ``image_size`` (H, W) [pixels] the preset is meant for
    (what ``dfmp demo --vision`` collects; training takes the dataset's size), ``crop_ratio`` of the
    random training crop, ``cnn_width`` the small CNN's first-layer channels; ``aux_object`` > 0 adds an
    auxiliary loss of that weight: the image features regress the sim's object state (a training-only target
    from ``data/object_state``; the policy is still conditioned on cameras + proprioception alone).

    ``state_hidden``: widths of the state encoder's MLP (``obs_encoder.state_hidden``; empty = the state as is);
    ``policy_options``: (key, value) pairs of policy config offered to each policy that reads the key (e.g. DFMP's
    ``loss``); ``--set`` overrides both.
    """

    T_o: int = 2
    T_p: int = 16
    T_a: int = 8
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 256
    flow_steps: int = 10
    ema_power: float = 0.75
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    steps: int = 100_000
    batch_size: int = 64
    grad_clip: float = 1.0
    obs_noise: float = 0.0
    tokenizer: str = "bin"
    vocab: int = 256
    cameras: tuple[str, ...] = ()
    backbone: str = "resnet18"
    image_size: tuple[int, int] = (96, 96)
    crop_ratio: float = 0.9
    cnn_width: int = 16
    aux_object: float = 0.0
    state_hidden: tuple[int, ...] = ()
    policy_options: tuple[tuple[str, Any], ...] = ()
    checkpoint_every: int = 5_000
    val_every: int = 1_000
    log_every: int = 50

    def __post_init__(self) -> None:
        if not self.aux_object >= 0.0:
            raise TrainError(f"aux_object is a loss weight and must be >= 0, got {self.aux_object}")
        if not 0.0 <= self.obs_noise < 1.0:
            raise TrainError(f"obs_noise is a std in normalized [-1, 1] units and must be in [0, 1), got {self.obs_noise}")

    @classmethod
    def from_json(cls, data: dict) -> Preset:
        """The preset a run's ``config.json`` saved (``asdict`` there): JSON lists back to the tuples the fields hold
        (``policy_options``' pairs included); fields the run predates keep their defaults."""
        def tuples(v):  # a JSON list, and the lists inside it (policy_options' pairs), as tuples
            return tuple(tuples(x) for x in v) if isinstance(v, list) else v

        return cls(**{k: tuples(v) for k, v in data.items()})

    def with_overrides(self, **kw) -> Preset:
        """A copy with the non-None keyword values replaced (unknown names raise)."""
        fields = set(asdict(self))
        unknown = set(kw) - fields
        if unknown:
            raise TrainError(f"unknown preset fields {sorted(unknown)}; allowed: {sorted(fields)}")
        return replace(self, **{k: v for k, v in kw.items() if v is not None})

    def obs_encoder_config(self, aux_dim: int = 0) -> dict:
        """The policy's ``obs_encoder`` config: the state MLP's widths and the cameras' encoders (empty when the
        preset has neither); ``aux_dim``: width of the auxiliary object-state target (used when ``aux_object`` > 0)."""
        config: dict = {"state_hidden": list(self.state_hidden)} if self.state_hidden else {}
        if not self.cameras:
            return config
        config.update(backbone=self.backbone, crop_ratio=self.crop_ratio, keypoint_head="linear")
        if self.aux_object > 0 and aux_dim > 0:
            config.update(aux_dim=int(aux_dim), aux_weight=float(self.aux_object))
        if self.backbone == "small_cnn":
            config["cnn_width"] = self.cnn_width
        return config

    def unet_config(self) -> dict:
        return {
            "down_dims": list(self.down_dims),
            "kernel_size": self.kernel_size,
            "n_groups": self.n_groups,
            "step_embed_dim": self.step_embed_dim,
        }


_PAPER = Preset()
_CPU = Preset(down_dims=(64, 128), step_embed_dim=64, lr=1e-3, warmup_steps=50, steps=2_000,
              checkpoint_every=500, val_every=250, log_every=20, vocab=64)

PRESETS: dict[str, Preset] = {
    "paper": _PAPER,
    "cpu_small": _CPU,
    "tiny": replace(_CPU, down_dims=(32, 64), step_embed_dim=32, steps=200, batch_size=32, warmup_steps=10,
                    checkpoint_every=100, val_every=100, log_every=10),
    "pick_place": replace(_PAPER, steps=50_000, cameras=("front",)),
    "avoid": replace(_PAPER, steps=20_000),
    "cup_stack": replace(_CPU, T_a=12, lr=2e-3, steps=24_000, state_hidden=(256, 256),
                         policy_options=(("loss", "ce"), ("label_sigma", 1.0))),
    "vision_paper": replace(_PAPER, steps=50_000, cameras=("front", "wrist"), backbone="resnet18",
                            image_size=(96, 96), crop_ratio=0.875),
    "vision_cpu": replace(_CPU, steps=5_000, cameras=("front", "wrist"), backbone="small_cnn",
                          image_size=(64, 64), crop_ratio=0.9, cnn_width=16),
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; unknown names list the table."""
    if name not in PRESETS:
        raise TrainError(f"unknown preset {name!r}; available: {', '.join(PRESETS)}")
    return PRESETS[name]
