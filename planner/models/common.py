"""What the four dynamics models share: config, backbone, normalisation, I/O shapes.

Every model maps (image (B, 4, h, w) normalised RGB-D, state (B, S) in SI,
actions (N, H, 2) in SI) to a :class:`Prediction` in SI units: per-step dP
(N, H, 3, body frame of the previous step), dR (N, H, 3, rotation vector),
bumpiness (N, H), and the integrated poses P (N, H, 3) / R (N, H, 3, 3) in the
start base_link frame (planner.geometry.integrate_deltas's convention).

Planning calls ``encode`` once on the B = 1 image and ``rollout`` on N = K
action sequences: the encoding broadcasts (nothing is copied K times).
Training calls ``forward`` with B = N.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np
import torch
from torch import nn
from torchvision.models import mobilenet_v3_small
from torchvision.models.mobilenetv3 import MobileNetV3, _mobilenet_v3_conf

from ..data import Normalization, resize_rgbd, rgbd_to_tensor
from ..geometry import CameraModel, clamp_pixels_torch, matrix_to_rpy_torch, project_base_torch, scale_camera

__all__ = [
    "ModelConfig",
    "Prediction",
    "DynamicsModel",
    "make_backbone",
    "shared_weights_own_norms",
    "BACKBONE_CHANNELS",
]

BACKBONE_CHANNELS = 576  # mobilenet_v3_small's last feature layer


@dataclasses.dataclass(kw_only=True)
class ModelConfig:
    """Settings every model has. Sizes are the CPU defaults (see docs/ARCHITECTURE.md)."""

    # Model input resolution, downscaled from the camera's 336x188 by 3 (see
    # bench numbers in the architecture notes: about 2.2x cheaper to train
    # than 168x94, and with `dilated` the feature map is still 4 x 7 cells).
    image_width: int = 112
    image_height: int = 64
    state_dim: int = 8
    action_dim: int = 2
    horizon: int = 10  # default rollout length; models accept any H
    dt: float = 0.3
    # Output stride 16 instead of 32 (torchvision's dilated last stage): at
    # our small inputs a stride-32 map would be only 2 x 4 cells, too coarse
    # to crop from.
    dilated: bool = True
    # A finer feature map (Learning v2, docs/LEARNING.md): 8 dilates the last
    # two stages instead (stride 8: 8 x 14 cells at 112 x 64, the same
    # weights, ~4x the late layers' work). None: ``dilated`` decides (16 or 32).
    output_stride: int | None = None
    image_embed: int = 128
    state_embed: int = 64
    action_embed: int = 32
    hidden: int = 128  # LSTM width
    head_hidden: int = 64
    # MobileNetV3 uses BN momentum 0.01, tuned for long ImageNet runs; short
    # from-scratch runs need the running statistics to catch up faster.
    bn_momentum: float = 0.1

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if k not in fields:
                continue
            kw[k] = tuple(v) if isinstance(v, list) else v
        return cls(**kw)


@dataclasses.dataclass
class Prediction:
    dp: torch.Tensor  # (N, H, 3) m, body frame of step h-1
    dr: torch.Tensor  # (N, H, 3) rad, rotation vector of R_{h-1}^T R_h
    bump: torch.Tensor  # (N, H) (m/s^2)^2
    positions: torch.Tensor  # (N, H, 3) P_h in the start frame
    rotations: torch.Tensor  # (N, H, 3, 3) R_h, body h -> start frame
    crop_uv: torch.Tensor | None = None  # (N, H, 2) crop centres, model-input pixels

    def rpy(self) -> torch.Tensor:
        """(N, H, 3) roll, pitch, yaw of R_h in the start frame (what J_ori penalises)."""
        return matrix_to_rpy_torch(self.rotations)


def _strided_features(output_stride: int) -> nn.Sequential:
    """MobileNetV3-small features whose stride-2 blocks past ``output_stride``
    dilate instead (torchvision's ``dilated=True`` is this for 16)."""
    if output_stride not in (8, 16, 32):
        raise ValueError(f"output_stride must be 8, 16 or 32, got {output_stride}")
    setting, last_channel = _mobilenet_v3_conf("mobilenet_v3_small")
    stride, dilation = 2, 1  # the stem halves the input
    for cnf in setting:
        if cnf.stride == 2:
            if stride * 2 > output_stride:
                dilation *= 2  # InvertedResidual: a dilated block does not stride
            else:
                stride *= 2
        cnf.dilation = dilation
    return MobileNetV3(setting, last_channel).features


def make_backbone(
    *, in_channels: int = 4, dilated: bool = True, bn_momentum: float = 0.1, output_stride: int | None = None
) -> nn.Sequential:
    """MobileNetV3-small features (no classifier), first conv widened to RGB-D.

    ``output_stride`` (8, 16, 32) overrides ``dilated`` (True: 16, False: 32).
    Never downloads weights (weights=None): the project trains from scratch.
    """
    if output_stride is None:
        features = mobilenet_v3_small(weights=None, dilated=dilated).features
    else:
        features = _strided_features(output_stride)
    old = features[0][0]
    features[0][0] = nn.Conv2d(
        in_channels, old.out_channels, kernel_size=old.kernel_size, stride=old.stride, padding=old.padding, bias=False
    )
    nn.init.kaiming_normal_(features[0][0].weight, mode="fan_out")
    for m in features.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.momentum = bn_momentum
    return features


def shared_weights_own_norms(module: nn.Module) -> nn.Module:
    """A twin of ``module`` that uses the same parameters except its BatchNorm
    layers', which are its own (weights and running statistics): two inputs
    of different statistics through one set of filters, each normalised by
    its own."""
    twin = copy.deepcopy(module)
    for mine, theirs in zip(twin.modules(), module.modules()):
        if isinstance(mine, nn.modules.batchnorm._BatchNorm):
            continue
        for name, _ in list(mine.named_parameters(recurse=False)):
            setattr(mine, name, getattr(theirs, name))
    return twin


def mlp(sizes: list[int], *, zero_last: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    if zero_last:
        # Start at the label mean: a sane first rollout and a loss that starts near 1.
        last = layers[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
    return nn.Sequential(*layers)


class DynamicsModel(nn.Module):
    """Base: normalisation buffers, camera at model resolution, encode/rollout API."""

    name: str = "base"
    config_class = ModelConfig
    # buffers (register_buffer), declared so that type checkers see tensors
    K: torch.Tensor
    T_camera_base: torch.Tensor
    state_mean: torch.Tensor
    state_std: torch.Tensor
    action_mean: torch.Tensor
    action_std: torch.Tensor
    dp_mean: torch.Tensor
    dp_std: torch.Tensor
    dr_mean: torch.Tensor
    dr_std: torch.Tensor
    bump_mean: torch.Tensor
    bump_std: torch.Tensor

    def __init__(self, *, config: ModelConfig, camera: CameraModel, normalization: Normalization | None = None):
        super().__init__()
        self.config = config
        self.camera = camera  # native camera; saved with the weights
        self.normalization = normalization or Normalization()
        cam = scale_camera(camera, width=config.image_width, height=config.image_height)
        self.model_camera = cam
        self.register_buffer("K", torch.tensor(cam.K, dtype=torch.float32))
        self.register_buffer("T_camera_base", torch.tensor(cam.T_camera_base, dtype=torch.float32))
        n = self.normalization
        for key, val in (
            ("state_mean", n.state_mean),
            ("state_std", n.state_std),
            ("action_mean", n.action_mean),
            ("action_std", n.action_std),
            ("dp_mean", n.dp_mean),
            ("dp_std", n.dp_std),
            ("dr_mean", n.dr_mean),
            ("dr_std", n.dr_std),
            ("bump_mean", [n.bump_mean]),
            ("bump_std", [n.bump_std]),
        ):
            self.register_buffer(key, torch.tensor(val, dtype=torch.float32))
        if len(n.state_mean) != config.state_dim:
            raise ValueError(
                f"normalisation has {len(n.state_mean)} state entries, config.state_dim={config.state_dim}"
            )

    # --- normalisation ---------------------------------------------------
    def norm_state(self, state: torch.Tensor) -> torch.Tensor:
        return (state - self.state_mean) / self.state_std

    def norm_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.action_mean) / self.action_std

    def denorm_pose(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(.., 6) network output -> dP, dR in SI."""
        return raw[..., :3] * self.dp_std + self.dp_mean, raw[..., 3:6] * self.dr_std + self.dr_mean

    def denorm_bump(self, raw: torch.Tensor) -> torch.Tensor:
        return raw[..., 0] * self.bump_std[0] + self.bump_mean[0]

    # --- camera ------------------------------------------------------------
    def project_to_pixels(self, points: torch.Tensor, *, z_min: float = 0.1) -> torch.Tensor:
        """(.., 3) start-frame base_link points -> (.., 2) model-input pixels (not clamped)."""
        uv, _ = project_base_torch(points, self.K, self.T_camera_base, z_min=z_min)
        return uv

    def clamp_to_image(self, uv: torch.Tensor, *, margin_u: float = 0.0, margin_v: float = 0.0) -> torch.Tensor:
        w, h = self.config.image_width, self.config.image_height
        mu = min(margin_u, (w - 1) / 2)
        mv = min(margin_v, (h - 1) / 2)
        return clamp_pixels_torch(uv, width=w, height=h, margin_u=mu, margin_v=mv)

    def prepare_image(self, rgb: np.ndarray, depth_m: np.ndarray) -> torch.Tensor:
        """A native camera frame (H, W, 3) uint8 + (H, W) metres -> (1, 4, h, w) model input."""
        c, n = self.config, self.normalization
        rgb_s, depth_mm = resize_rgbd(rgb, depth_m, width=c.image_width, height=c.image_height, depth_max=n.depth_max)
        return rgbd_to_tensor(rgb_s, depth_mm, norm=n)[None].to(self.K.device)

    # --- the API -----------------------------------------------------------
    def encode(self, image: torch.Tensor, state: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def rollout(self, encoding: dict[str, torch.Tensor], actions: torch.Tensor) -> Prediction:
        raise NotImplementedError

    def plan_rollout(self, encoding: dict[str, torch.Tensor], actions: torch.Tensor) -> Prediction:
        """What the planner calls: ``rollout``'s prediction, computed by the model's inference path
        (planner.models.fast, from the same weights) where it has one and the call is the planner's
        (one encoded image, no gradients); otherwise ``rollout`` itself."""
        return self.rollout(encoding, actions)

    def forward(self, image: torch.Tensor, state: torch.Tensor, actions: torch.Tensor) -> Prediction:
        return self.rollout(self.encode(image, state), actions)

    @staticmethod
    def broadcast(x: torch.Tensor, n: int) -> torch.Tensor:
        """An encoding tensor with batch 1 (one image, K samples) or n, as batch n."""
        if x.shape[0] == n:
            return x
        if x.shape[0] == 1:
            return x.expand(n, *x.shape[1:])
        raise ValueError(f"encoding batch {x.shape[0]} does not broadcast to {n} action sequences")

    @staticmethod
    def batch_index(b: int, n: int, device) -> torch.Tensor:
        """Which encoded image each of n rollouts reads (roi_align's box batch index)."""
        if b == n:
            return torch.arange(n, device=device, dtype=torch.float32)
        if b == 1:
            return torch.zeros(n, device=device, dtype=torch.float32)
        raise ValueError(f"encoding batch {b} does not broadcast to {n} action sequences")


class GlobalEncoder(nn.Module):
    """Image -> (feature map, pooled vector); state -> vector. Shared by all models."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.backbone = make_backbone(
            dilated=config.dilated, bn_momentum=config.bn_momentum, output_stride=config.output_stride
        )
        self.image_fc = nn.Sequential(nn.Linear(BACKBONE_CHANNELS, config.image_embed), nn.ReLU())
        self.state_fc = nn.Sequential(nn.Linear(config.state_dim, config.state_embed), nn.ReLU())

    def forward(self, image: torch.Tensor, state_n: torch.Tensor):
        fmap = self.backbone(image)
        g = self.image_fc(fmap.mean(dim=(2, 3)))
        s = self.state_fc(state_n)
        return fmap, g, s


class InitialState(nn.Module):
    """(image vector, state vector) -> an LSTM's initial (h0, c0), as in BADGR and Fig. 4b."""

    def __init__(self, in_dim: int, hidden: int):
        super().__init__()
        self.fc = nn.Linear(in_dim, 2 * hidden)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h, c = self.fc(z).chunk(2, dim=-1)
        return torch.tanh(h), c
