"""The view-selection policy (supplementary "Architecture of policy network").

Two branches: the current RGB view through five 3x3 stride-2 conv2d layers (32, 32, 64, 64, 128),
the GRU memory (gradient stopped) through five 3^3 stride-2 conv3d layers (16, 32, 32, 64, 128);
each layer followed by leaky ReLU(0.2) and batch norm, as the table says. Flattened, concatenated,
then fc(policy_fc) - fc(policy_fc) - fc(8) logits over :data:`garnet_lib.camera.ACTIONS`
(the paper: fc(4096) twice; ``policy_fc`` scales it per profile).
"""
from __future__ import annotations

import torch
import torch.nn as nn

from ..camera import ACTIONS
from .unet import LEAK, Conv3d, Net

RGB_CHANNELS = (32, 32, 64, 64, 128)
MEMORY_CHANNELS = (16, 32, 32, 64, 128)


def _side(s: int, n: int) -> int:
    for _ in range(n):
        s = (s - 1) // 2 + 1  # 3x3 conv, stride 2, padding 1
    return s


class PolicyNet(Net):
    """``forward(rgb (B, 3, H, W), memory (B, C, S, S, S)) -> logits (B, 8)`` (float32).

    Args:
        profile: ``data.image_size``, ``data.grid_size``, ``model.gru_channels`` (the memory's C)
            and ``model.policy_fc``; memory_channels overrides C (e.g. for an LSM memory).
    """

    def __init__(self, profile, memory_channels: int | None = None):
        super().__init__()
        m, d = profile.model, profile.data
        C = int(memory_channels or m.gru_channels)
        layers, prev = [], 3
        for c in RGB_CHANNELS:
            layers += [nn.Conv2d(prev, c, 3, 2, 1), nn.LeakyReLU(LEAK, inplace=True), nn.BatchNorm2d(c)]
            prev = c
        self.rgb_branch = nn.Sequential(*layers)
        layers, prev = [], C
        for c in MEMORY_CHANNELS:
            layers += [Conv3d(prev, c, 3, 2, 1), nn.LeakyReLU(LEAK, inplace=True), nn.BatchNorm3d(c)]
            prev = c
        self.memory_branch = nn.Sequential(*layers)
        n_rgb = RGB_CHANNELS[-1] * _side(d.image_size, len(RGB_CHANNELS)) ** 2
        n_mem = MEMORY_CHANNELS[-1] * _side(d.grid_size, len(MEMORY_CHANNELS)) ** 3
        fc = int(m.policy_fc)
        self.head = nn.Sequential(
            nn.Linear(n_rgb + n_mem, fc), nn.LeakyReLU(LEAK, inplace=True), nn.BatchNorm1d(fc),
            nn.Linear(fc, fc), nn.LeakyReLU(LEAK, inplace=True), nn.BatchNorm1d(fc),
            nn.Linear(fc, len(ACTIONS)),
        )
        self.memory_channels = C

    def forward(self, rgb: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        if rgb.dim() != 4 or memory.dim() != 5:
            raise ValueError(f"PolicyNet expects rgb (B, 3, H, W) and memory (B, C, S, S, S), "
                             f"got {tuple(rgb.shape)} and {tuple(memory.shape)}")
        a = self.rgb_branch(self.cl(rgb - 0.5)).flatten(1)
        b = self.memory_branch(self.cl(memory.detach())).flatten(1)
        return self.head(torch.cat([a, b.to(a.dtype)], dim=1)).float()
