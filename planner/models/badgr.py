"""BADGR baselines (paper Table 1, rows 1-2): global image encoding, no cropping.

The image (MobileNetV3 features pooled to a vector) and the state make the
initial hidden state of an LSTM that reads only the actions; a multi-head MLP
turns each step's output into dP, dR and bumpiness. BADGR-Original has one
LSTM for everything; BADGR-Modified has one for position/orientation and one
for bumpiness. Poses are integrated after the LSTM, since nothing inside the
rollout depends on them.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from ..geometry import integrate_deltas_torch
from . import fast
from .common import DynamicsModel, GlobalEncoder, InitialState, ModelConfig, Prediction, mlp

__all__ = ["BadgrOriginalConfig", "BadgrModifiedConfig", "BadgrOriginal", "BadgrModified"]


@dataclasses.dataclass(kw_only=True)
class BadgrOriginalConfig(ModelConfig):
    pass


@dataclasses.dataclass(kw_only=True)
class BadgrModifiedConfig(ModelConfig):
    pass


class _Badgr(DynamicsModel):
    two_lstms: bool = False

    def __init__(self, *, config, camera, normalization=None):
        super().__init__(config=config, camera=camera, normalization=normalization)
        c = config
        self.encoder = GlobalEncoder(c)
        self.action_fc = nn.Sequential(nn.Linear(c.action_dim, c.action_embed), nn.ReLU())
        z = c.image_embed + c.state_embed
        self.init_pos = InitialState(z, c.hidden)
        self.lstm_pos = nn.LSTM(c.action_embed, c.hidden, batch_first=True)
        if self.two_lstms:
            self.init_bump = InitialState(z, c.hidden)
            self.lstm_bump = nn.LSTM(c.action_embed, c.hidden, batch_first=True)
        self.head_dp = mlp([c.hidden, c.head_hidden, 3], zero_last=True)
        self.head_dr = mlp([c.hidden, c.head_hidden, 3], zero_last=True)
        self.head_bump = mlp([c.hidden, c.head_hidden, 1], zero_last=True)

    def encode(self, image, state):
        _, g, s = self.encoder(image, self.norm_state(state))
        z = torch.cat([g, s], dim=-1)
        enc = {}
        enc["h_pos"], enc["c_pos"] = self.init_pos(z)
        if self.two_lstms:
            enc["h_bump"], enc["c_bump"] = self.init_bump(z)
        return enc

    def rollout(self, encoding, actions):
        n = actions.shape[0]
        x = self.action_fc(self.norm_actions(actions))  # (N, H, E): a_{t+h} for h = 1..H

        def run(lstm, h, c):
            h0 = self.broadcast(h, n).unsqueeze(0).contiguous()
            c0 = self.broadcast(c, n).unsqueeze(0).contiguous()
            out, _ = lstm(x, (h0, c0))
            return out

        out_pos = run(self.lstm_pos, encoding["h_pos"], encoding["c_pos"])
        out_bump = run(self.lstm_bump, encoding["h_bump"], encoding["c_bump"]) if self.two_lstms else out_pos
        dp, dr = self.denorm_pose(torch.cat([self.head_dp(out_pos), self.head_dr(out_pos)], dim=-1))
        bump = self.denorm_bump(self.head_bump(out_bump))
        positions, rotations = integrate_deltas_torch(dp, dr)
        return Prediction(dp=dp, dr=dr, bump=bump, positions=positions, rotations=rotations)

    def plan_rollout(self, encoding, actions):
        if fast.fast_rollout_supported(encoding, actions):
            return fast.split_rollout(fast.badgr_rollout, self, encoding, actions)
        return self.rollout(encoding, actions)


class BadgrOriginal(_Badgr):
    name = "badgr_original"
    config_class = BadgrOriginalConfig
    two_lstms = False


class BadgrModified(_Badgr):
    name = "badgr_modified"
    config_class = BadgrModifiedConfig
    two_lstms = True
