"""Cropping models (paper Table 1, rows 3-4), rolled out as in Algorithm 1.

Both start from a global encoding (image vector + state -> the initial
hidden states of two LSTMs, pos/ori and bumpiness; Fig. 4b) and then, at every
step, look at the part of the image where the robot is predicted to be:

- ``crop_lstm`` (Crop-LSTM, the paper's model): the MobileNetV3 feature map is
  computed once per image, its channels reduced by a 1x1 conv, and each step
  crops a few cells around the projected position (roi_align).
- ``crop_image`` (ablation): each step crops an RGB-D patch of the input image
  around the projected position and runs MobileNetV3 on it.

The crop point is the predicted base_link position P_{h-1} (plus an optional
body-frame offset, e.g. to the ground under base_link), projected with the
camera at model resolution. The first one is the robot's own origin, which is
behind/below the camera: its depth is clamped to ``z_min`` and the pixel
clamped into the image, which puts it at the bottom centre (as in the paper).
Crop boxes are kept inside the image/feature map (``crop_inside``).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn
from torchvision.ops import roi_align

from ..geometry import integrate_step_torch, pixels_to_feature_cells
from . import fast
from .common import (
    BACKBONE_CHANNELS,
    DynamicsModel,
    GlobalEncoder,
    InitialState,
    ModelConfig,
    Prediction,
    mlp,
    shared_weights_own_norms,
)

__all__ = ["CropLSTMConfig", "CropImageConfig", "CropLSTM", "CropImage"]


@dataclasses.dataclass(kw_only=True)
class _CropConfig(ModelConfig):
    crop_embed: int = 64
    z_min: float = 0.1  # m, smallest optical depth used to project (see module docstring)
    crop_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # body-frame point cropped around
    crop_inside: bool = True  # keep the crop box inside the image / feature map
    # The crop location follows the prediction but does not pass gradients
    # back into it: bilinear sampling's gradient w.r.t. position is noisy and
    # the position heads already get a direct loss.
    detach_crop: bool = True


@dataclasses.dataclass(kw_only=True)
class CropLSTMConfig(_CropConfig):
    # 1x1 conv before cropping: 576 channels make a K=1024 rollout ~10x slower on a CPU.
    crop_channels: int = 32
    crop_cells: float = 2.0  # crop window side, in feature-map cells (stride 16 px each)
    crop_samples: int = 2  # roi_align output is crop_samples x crop_samples bins
    sampling_ratio: int = 2  # bilinear samples per bin side (averaged)


@dataclasses.dataclass(kw_only=True)
class CropImageConfig(_CropConfig):
    # Same footprint as Crop-LSTM's crop: 2 cells x 16 px.
    patch_size: int = 32
    # The patches' own BatchNorm (same filters): see CropImage. Off in the shipped configs.
    patch_norm: bool = False


class _CropModel(DynamicsModel):
    """Two LSTM cells stepped by hand, because each step's input depends on the last output."""

    config: _CropConfig
    crop_offset: torch.Tensor

    def __init__(self, *, config, camera, normalization=None):
        super().__init__(config=config, camera=camera, normalization=normalization)
        c = config
        self.encoder = GlobalEncoder(c)
        self.action_fc = nn.Sequential(nn.Linear(c.action_dim, c.action_embed), nn.ReLU())
        z = c.image_embed + c.state_embed
        self.init_pos = InitialState(z, c.hidden)
        self.init_bump = InitialState(z, c.hidden)
        step_in = c.action_embed + c.crop_embed + c.state_embed  # f(s_t, a_{t+h}, c_{t+h})
        self.cell_pos = nn.LSTMCell(step_in, c.hidden)
        self.cell_bump = nn.LSTMCell(step_in, c.hidden)
        self.head_dp = mlp([c.hidden, c.head_hidden, 3], zero_last=True)
        self.head_dr = mlp([c.hidden, c.head_hidden, 3], zero_last=True)
        self.head_bump = mlp([c.hidden, c.head_hidden, 1], zero_last=True)
        self.register_buffer("crop_offset", torch.tensor(c.crop_offset, dtype=torch.float32))
        self._has_offset = any(float(x) != 0.0 for x in c.crop_offset)

    # Subclasses: what to keep of the image, and how to crop it.
    def _encode_image(self, image, fmap) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def crop(self, encoding, P, R) -> tuple[torch.Tensor, torch.Tensor]:
        """Crop(P): features around the projection of pose (P, R); also the crop centre (pixels)."""
        raise NotImplementedError

    def crop_point_pixels(self, P, R) -> torch.Tensor:
        """Algorithm 1's Crop, line 1: project P_{x,y,z} into the image (unclamped pixels)."""
        if self.config.detach_crop:
            P, R = P.detach(), R.detach()
        point = P + R @ self.crop_offset if self._has_offset else P
        return self.project_to_pixels(point, z_min=self.config.z_min)

    def encode(self, image, state):
        s_n = self.norm_state(state)
        fmap, g, s = self.encoder(image, s_n)
        z = torch.cat([g, s], dim=-1)
        enc = {"state_embed": s}
        enc["h_pos"], enc["c_pos"] = self.init_pos(z)
        enc["h_bump"], enc["c_bump"] = self.init_bump(z)
        enc.update(self._encode_image(image, fmap))
        return enc

    def rollout(self, encoding, actions):
        n, H = actions.shape[:2]
        a = self.action_fc(self.norm_actions(actions))  # a_{t+h}, h = 1..H
        s = self.broadcast(encoding["state_embed"], n)
        h_p, c_p = self.broadcast(encoding["h_pos"], n), self.broadcast(encoding["c_pos"], n)
        h_b, c_b = self.broadcast(encoding["h_bump"], n), self.broadcast(encoding["c_bump"], n)
        # initialize P_t, R_t: the robot's own pose in its own frame
        P = actions.new_zeros(n, 3)
        R = torch.eye(3, dtype=actions.dtype, device=actions.device).expand(n, 3, 3)
        out = {k: [] for k in ("dp", "dr", "bump", "P", "R", "uv")}
        for h in range(H):
            c, uv = self.crop(encoding, P, R)  # c_{t+h} = Crop(P_{t+h-1})
            x = torch.cat([a[:, h], c, s], dim=-1)
            h_p, c_p = self.cell_pos(x, (h_p, c_p))  # inference f(s_t, a_{t+h}, c_{t+h})
            h_b, c_b = self.cell_bump(x, (h_b, c_b))
            dP, dR = self.denorm_pose(torch.cat([self.head_dp(h_p), self.head_dr(h_p)], dim=-1))
            B = self.denorm_bump(self.head_bump(h_b))
            P, R = integrate_step_torch(P, R, dP, dR)  # P_{t+h} = P_{t+h-1} + R_{t+h-1} dP; R_{t+h} = R_{t+h-1} dR
            for k, v in zip(out, (dP, dR, B, P, R, uv)):
                out[k].append(v)
        st = {k: torch.stack(v, dim=1) for k, v in out.items()}
        return Prediction(
            dp=st["dp"], dr=st["dr"], bump=st["bump"], positions=st["P"], rotations=st["R"], crop_uv=st["uv"]
        )


class CropLSTM(_CropModel):
    """Crop-LSTM: crop the (channel-reduced) feature map, computed once per image."""

    name = "crop_lstm"
    config_class = CropLSTMConfig

    def __init__(self, *, config: CropLSTMConfig, camera, normalization=None):
        super().__init__(config=config, camera=camera, normalization=normalization)
        c = config
        self.reduce = nn.Sequential(nn.Conv2d(BACKBONE_CHANNELS, c.crop_channels, 1), nn.ReLU())
        self.crop_fc = nn.Sequential(nn.Linear(c.crop_channels * c.crop_samples**2, c.crop_embed), nn.ReLU())

    def _encode_image(self, image, fmap):
        return {"fmap": self.reduce(fmap)}

    def plan_rollout(self, encoding, actions):
        if fast.fast_rollout_supported(encoding, actions):
            return fast.split_rollout(fast.crop_lstm_rollout, self, encoding, actions)
        return self.rollout(encoding, actions)

    def crop(self, encoding, P, R):
        c = self.config
        fmap = encoding["fmap"]
        b, _, hf, wf = fmap.shape
        w, h = c.image_width, c.image_height
        uv = self.clamp_to_image(self.crop_point_pixels(P, R))
        # Lines 2-3 of Crop: pixel -> feature-map cell (centres at integers).
        cell = pixels_to_feature_cells(uv, image_size=(w, h), feature_size=(wf, hf))
        half = c.crop_cells / 2
        if c.crop_inside:
            cu = cell[:, 0].clamp(min(half - 0.5, (wf - 1) / 2), max(wf - 0.5 - half, (wf - 1) / 2))
            cv = cell[:, 1].clamp(min(half - 0.5, (hf - 1) / 2), max(hf - 0.5 - half, (hf - 1) / 2))
            cell = torch.stack([cu, cv], dim=-1)
            uv = torch.stack([(cu + 0.5) * w / wf - 0.5, (cv + 0.5) * h / hf - 0.5], dim=-1)
        # roi_align(aligned=True) uses corner coordinates: cell i spans [i, i + 1).
        ctr = cell + 0.5
        boxes = torch.cat([self.batch_index(b, P.shape[0], P.device)[:, None], ctr - half, ctr + half], dim=-1).to(
            fmap.dtype
        )
        feats = roi_align(
            fmap, boxes, output_size=c.crop_samples, spatial_scale=1.0, sampling_ratio=c.sampling_ratio, aligned=True
        )  # line 4: select the features c
        return self.crop_fc(feats.flatten(1)), uv


class CropImage(_CropModel):
    """Ablation: crop the RGB-D image and run MobileNetV3 on the patch at every step.

    The BatchNorm artefact: the patches go through the global encoder's
    MobileNetV3, BatchNorm layers included. In training each call normalises
    by its own batch's statistics and pulls the running statistics towards
    them (momentum 0.1), and a forward makes one call on the whole images and
    H (10) on 32 x 32 patches of the ground ahead, whose statistics differ
    (a narrower scene, a 2 x 2 last map). At evaluation the whole image is
    then normalised by running statistics that are mostly the patches', not
    the ones it was trained with: the global encoding -- the LSTMs' initial
    state -- shifts between training and evaluation, which penalises this
    row of Table 1 and planning with it. ``patch_norm`` gives the patch pass
    its own BatchNorm layers (same filters, :func:`shared_weights_own_norms`),
    so each input is normalised by its own statistics in both modes.
    """

    name = "crop_image"
    config_class = CropImageConfig
    config: CropImageConfig

    def __init__(self, *, config: CropImageConfig, camera, normalization=None):
        super().__init__(config=config, camera=camera, normalization=normalization)
        self.crop_fc = nn.Sequential(nn.Linear(BACKBONE_CHANNELS, config.crop_embed), nn.ReLU())
        self.patch_backbone = shared_weights_own_norms(self.encoder.backbone) if config.patch_norm else None

    def _encode_image(self, image, fmap):
        return {"image": image}

    def crop(self, encoding, P, R):
        c = self.config
        image = encoding["image"]
        half = c.patch_size / 2
        uv = self.crop_point_pixels(P, R)
        margin = half - 0.5 if c.crop_inside else 0.0
        uv = self.clamp_to_image(uv, margin_u=margin, margin_v=margin)
        ctr = uv + 0.5  # corner coordinates for roi_align(aligned=True)
        boxes = torch.cat(
            [self.batch_index(image.shape[0], P.shape[0], P.device)[:, None], ctr - half, ctr + half], dim=-1
        ).to(image.dtype)
        patch = roi_align(image, boxes, output_size=c.patch_size, spatial_scale=1.0, sampling_ratio=1, aligned=True)
        backbone = self.encoder.backbone if self.patch_backbone is None else self.patch_backbone
        f = backbone(patch).mean(dim=(2, 3))  # MobileNetV3 on every patch, every step
        return self.crop_fc(f), uv
