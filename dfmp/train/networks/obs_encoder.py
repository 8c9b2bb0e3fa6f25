"""Observation encoders: an observation window -> one flat condition vector (B, cond_dim).

Observation dict (normalized state, raw images), as every policy receives it:
    ``"state"``:         (B, T_o, D_o) float, normalized to [-1, 1]
    ``"images/<cam>"``:  (B, T_o, H, W, 3) uint8, one entry per camera in ``PolicyShapes.cameras``
    ``"ee_xyz"``:        (B, T_o, ee_dim) float, normalized, each arm's TCP position (only with ``ee_dim`` > 0)

Per step, the state (with the TCP positions appended, when the encoder has ``ee_dim``) goes through an
identity or an MLP, each camera through its own conv backbone (the paper's ResNet-18 with GroupNorm instead
of BatchNorm, or a three-layer CNN that trains on a CPU), a spatial-softmax keypoint head, random crop while training and centre crop at evaluation;
the per-step features are concatenated over T_o.

Auxiliary target (``aux_dim`` > 0, training only): a small MLP head regresses a privileged target
(the sim's normalized object state, ``"aux/object_state"`` (B, T_o, aux_dim)) from each step's camera
features, and :meth:`ObsEncoder.aux_loss` adds its mean squared error (weighted ``aux_weight``) to the
policy's loss. It teaches the image encoder where the object is; the deployed policy still sees only
images and proprioception (the head is never run at inference).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dfmp.train.errors import TrainError


class SpatialSoftmax(nn.Module):
    """Feature map (B, C, H, W) -> expected image coordinates of ``num_kp`` keypoints (B, 2·num_kp) in [-1, 1].

    Keypoint k's attention is ``softmax(l_k / τ)`` over the H·W cells, l_k a 1×1 convolution of the map;
    with ``learn_temperature`` τ = exp(log_τ) is learned (one per encoder, initialised to 1), so the
    attention can sharpen onto a small object instead of staying a blur that barely moves with it.
    """

    def __init__(self, in_channels: int, num_kp: int, learn_temperature: bool = False) -> None:
        super().__init__()
        self.keypoints = nn.Conv2d(in_channels, num_kp, 1)
        self.num_kp = num_kp
        self.log_temperature = nn.Parameter(torch.zeros(())) if learn_temperature else None

    def forward(self, feat: Tensor) -> Tensor:
        b, _, h, w = feat.shape
        logits = self.keypoints(feat).flatten(2)  # (B, K, H·W)
        if self.log_temperature is not None:
            logits = logits * torch.exp(-self.log_temperature)
        attn = logits.softmax(dim=-1)
        ys = torch.linspace(-1.0, 1.0, h, device=feat.device, dtype=feat.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=feat.device, dtype=feat.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        ex = (attn * grid_x.reshape(1, 1, -1)).sum(-1)
        ey = (attn * grid_y.reshape(1, 1, -1)).sum(-1)
        return torch.stack([ex, ey], dim=-1).reshape(b, 2 * self.num_kp)


def _group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // 16), channels)


class CameraEncoder(nn.Module):
    """One camera: uint8 (N, H, W, 3) -> features (N, out_dim), through ``backbone`` (a conv net giving a
    (N, C, h, w) feature map), a spatial-softmax keypoint head and a linear layer.

    Training mode takes a random ``crop`` (per image), evaluation the centre crop; pixels are scaled
    to [-1, 1] on the encoder's device. ``keypoint_head``: ``"linear"`` (keypoints -> Linear, as
    robomimic's visual core; with a learned softmax temperature) or ``"linear_relu"`` (a ReLU after the
    Linear and a fixed temperature: what checkpoints from before that choice use; in a trained pick_place
    policy it left the block's position a ~1e-3 wiggle in the features, which the U-Net ignored).
    """

    HEADS = ("linear", "linear_relu")

    def __init__(self, backbone: nn.Module, channels: int, image_size: tuple[int, int], crop_ratio: float = 0.9,
                 num_kp: int = 32, out_dim: int = 64, keypoint_head: str = "linear_relu") -> None:
        super().__init__()
        if not 0.5 <= crop_ratio <= 1.0:
            raise TrainError(f"crop_ratio must be in [0.5, 1], got {crop_ratio}")
        self.crop = (max(1, int(round(image_size[0] * crop_ratio))), max(1, int(round(image_size[1] * crop_ratio))))
        self.image_size = tuple(image_size)
        self.backbone = backbone
        if keypoint_head not in self.HEADS:
            raise TrainError(f"unknown keypoint_head {keypoint_head!r}; available: {', '.join(self.HEADS)}")
        relu = keypoint_head == "linear_relu"
        layers: list[nn.Module] = [SpatialSoftmax(channels, num_kp, learn_temperature=not relu), nn.Linear(2 * num_kp, out_dim)]
        self.head = nn.Sequential(*layers, *([nn.ReLU()] if relu else []))
        self.out_dim = out_dim

    def _crop(self, img: Tensor) -> Tensor:
        n, _, h, w = img.shape
        ch, cw = self.crop
        if (ch, cw) == (h, w):
            return img
        if not self.training:
            top, left = (h - ch) // 2, (w - cw) // 2
            return img[:, :, top : top + ch, left : left + cw]
        tops = torch.randint(0, h - ch + 1, (n,), device=img.device)
        lefts = torch.randint(0, w - cw + 1, (n,), device=img.device)
        rows = (tops[:, None] + torch.arange(ch, device=img.device)[None, :])[:, None, :, None]
        cols = (lefts[:, None] + torch.arange(cw, device=img.device)[None, :])[:, None, None, :]
        batch = torch.arange(n, device=img.device)[:, None, None, None]
        chans = torch.arange(img.shape[1], device=img.device)[None, :, None, None]
        return img[batch, chans, rows, cols]

    def forward(self, images: Tensor) -> Tensor:
        if images.ndim != 4 or images.shape[-1] != 3 or tuple(images.shape[1:3]) != self.image_size:
            raise TrainError(f"images must be (N, {self.image_size[0]}, {self.image_size[1]}, 3), got {tuple(images.shape)}")
        dtype = self.head[1].weight.dtype
        img = images.permute(0, 3, 1, 2).to(dtype) * (2.0 / 255.0) - 1.0
        return self.head(self.backbone(self._crop(img)))


def resnet18_backbone() -> tuple[nn.Module, int]:
    """ResNet-18 from torchvision (``weights=None``: nothing is downloaded) with GroupNorm instead of
    BatchNorm, without its pooling and classifier: (N, 3, H, W) -> (N, 512, H/32, W/32)."""
    import torchvision

    net = torchvision.models.resnet18(weights=None, norm_layer=_group_norm)
    return nn.Sequential(*list(net.children())[:-2]), 512


def small_cnn_backbone(width: int = 16) -> tuple[nn.Module, int]:
    """A three-layer conv net with GroupNorm, small enough to train on a 2-core CPU:
    (N, 3, H, W) -> (N, 2·width, H/4, W/4) (5×5 stride 2 to ``width`` channels, 3×3 stride 2 and 3×3
    stride 1 to ``2·width``)."""
    if width < 8 or width % 8:
        raise TrainError(f"cnn_width must be a multiple of 8 and >= 8, got {width}")
    w2 = 2 * width

    def block(cin: int, cout: int, k: int, stride: int) -> list[nn.Module]:
        return [nn.Conv2d(cin, cout, k, stride, k // 2), _group_norm(cout), nn.ReLU(inplace=True)]

    layers = [*block(3, width, 5, 2), *block(width, w2, 3, 2), *block(w2, w2, 3, 1)]
    return nn.Sequential(*layers), w2


BACKBONES = ("resnet18", "small_cnn")
"""Image backbones an ``obs_encoder`` config may name (``"backbone"``)."""


def make_camera_encoder(image_size: tuple[int, int], config: dict) -> CameraEncoder:
    """The per-camera encoder an ``obs_encoder`` config describes (see :class:`ObsEncoder`)."""
    name = config.get("backbone", "resnet18")
    if name == "resnet18":
        backbone, channels = resnet18_backbone()
    elif name == "small_cnn":
        backbone, channels = small_cnn_backbone(int(config.get("cnn_width", 16)))
    else:
        raise TrainError(f"unknown image backbone {name!r}; available: {', '.join(BACKBONES)}")
    return CameraEncoder(backbone, channels, image_size, crop_ratio=float(config.get("crop_ratio", 0.9)),
                         num_kp=int(config.get("num_kp", 32)), out_dim=int(config.get("image_feat", 64)),
                         keypoint_head=str(config.get("keypoint_head", "linear_relu")))


class StateEncoder(nn.Module):
    """State (N, D_o) -> (N, out_dim): identity (``hidden=()``) or an MLP with Mish activations."""

    def __init__(self, state_dim: int, hidden: tuple[int, ...] = ()) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        last = state_dim
        for width in hidden:
            layers += [nn.Linear(last, width), nn.Mish()]
            last = width
        self.net = nn.Sequential(*layers)
        self.out_dim = last

    def forward(self, state: Tensor) -> Tensor:
        return self.net(state)


class ObsEncoder(nn.Module):
    """Observation dict (see module docstring) -> cond (B, out_dim), out_dim = T_o · per-step features.

    Config keys (all optional): ``state_hidden`` (list of MLP widths, default none = identity),
    ``backbone`` (``"resnet18"``, the paper's, or ``"small_cnn"``, the CPU one), ``cnn_width`` (16, the
    small CNN's first layer), ``crop_ratio`` (0.9), ``num_kp`` (32), ``image_feat`` (64), ``keypoint_head`` (``"linear_relu"`` when
    absent, as older checkpoints; presets write ``"linear"``, see :class:`CameraEncoder`), ``aux_dim`` (0:
    none; else the width of the auxiliary target, see the module docstring), ``aux_weight`` (1.0) and ``ee_dim``
    (0: none; else 3 per arm: the TCP positions ``obs["ee_xyz"]`` are appended to each step's state before the state
    MLP, so a target written in TCP coordinates is a near-linear function of the input rather than of the joints'
    forward kinematics; set by ``dfmp train --tcp``).
    """

    ALLOWED = frozenset({"state_hidden", "backbone", "cnn_width", "crop_ratio", "num_kp", "image_feat", "aux_dim",
                         "aux_weight", "keypoint_head", "ee_dim"})
    AUX_KEY = "aux/object_state"
    """Observation key of the auxiliary target, (B, T_o, aux_dim) normalized; only training batches carry it."""
    EE_KEY = "ee_xyz"
    """Observation key of the TCP positions, (B, T_o, ee_dim) normalized (with ``ee_dim`` > 0)."""

    def __init__(self, obs_dim: int, T_o: int, cameras: tuple[str, ...], image_size: tuple[int, int], config: dict):
        super().__init__()
        unknown = set(config) - self.ALLOWED
        if unknown:
            raise TrainError(f"unknown obs_encoder config keys {sorted(unknown)}; allowed: {sorted(self.ALLOWED)}")
        self.obs_dim, self.T_o, self.cameras = obs_dim, T_o, tuple(cameras)
        self.ee_dim = int(config.get("ee_dim", 0))
        if self.ee_dim < 0 or self.ee_dim % 3:
            raise TrainError(f"ee_dim is 3 TCP coordinates per arm (0: none), got {self.ee_dim}")
        self.state = StateEncoder(obs_dim + self.ee_dim, tuple(config.get("state_hidden", ())))
        self.cams = nn.ModuleDict({cam: make_camera_encoder(image_size, config) for cam in self.cameras})
        per_step = self.state.out_dim + sum(c.out_dim for c in self.cams.values())
        self.out_dim = T_o * per_step
        self.aux_dim = int(config.get("aux_dim", 0))
        self.aux_weight = float(config.get("aux_weight", 1.0))
        if self.aux_dim < 0 or not self.aux_weight >= 0:
            raise TrainError(f"aux_dim must be >= 0 and aux_weight >= 0, got {self.aux_dim} and {self.aux_weight}")
        if self.aux_dim and not self.cameras:
            raise TrainError("an auxiliary object-state target (aux_dim > 0) needs cameras to read it from")
        image_dim = per_step - self.state.out_dim
        self.aux = (nn.Sequential(nn.Linear(image_dim, 128), nn.ReLU(), nn.Linear(128, self.aux_dim))
                    if self.aux_dim else None)

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        return self.encode(obs)[0]

    def aux_loss(self, obs: dict[str, Tensor], image_feats: Tensor) -> Tensor | None:
        """Weighted MSE of the auxiliary head on ``image_feats`` (B·T_o, F) against ``obs[AUX_KEY]``;
        None when this encoder has no head or the batch no target (inference, validation of old runs)."""
        target = obs.get(self.AUX_KEY)
        if self.aux is None or target is None:
            return None
        target = target.reshape(-1, self.aux_dim).to(image_feats.dtype)
        return self.aux_weight * ((self.aux(image_feats) - target) ** 2).mean()

    def encode(self, obs: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
        """(cond (B, out_dim), camera features (B·T_o, F) or None without cameras)."""
        state = obs.get("state")
        if state is None or state.ndim != 3 or tuple(state.shape[1:]) != (self.T_o, self.obs_dim):
            got = None if state is None else tuple(state.shape)
            raise TrainError(f"obs['state'] must be (B, {self.T_o}, {self.obs_dim}), got {got}")
        b = state.shape[0]
        if self.ee_dim:
            ee = obs.get(self.EE_KEY)
            if ee is None or tuple(ee.shape) != (b, self.T_o, self.ee_dim):
                got = None if ee is None else tuple(ee.shape)
                raise TrainError(f"obs[{self.EE_KEY!r}] (the TCP positions this policy is conditioned on) must be "
                                 f"({b}, {self.T_o}, {self.ee_dim}), got {got}")
            state = torch.cat([state, ee.to(state.dtype)], dim=-1)
        weight = next(self.state.parameters(), None)
        if weight is not None:
            state = state.to(weight.dtype)
        feats = [self.state(state.reshape(b * self.T_o, self.obs_dim + self.ee_dim))]
        for cam, enc in self.cams.items():
            img = obs.get(f"images/{cam}")
            if img is None:
                raise TrainError(f"obs has no 'images/{cam}'; keys present: {sorted(obs)}")
            feats.append(enc(img.reshape(b * self.T_o, *img.shape[2:])).to(feats[0].dtype))
        image_feats = torch.cat(feats[1:], dim=-1) if len(feats) > 1 else None
        return torch.cat(feats, dim=-1).reshape(b, self.out_dim), image_feats
