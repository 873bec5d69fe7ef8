"""A toy image encoder, added as this one file plus its registration line: the per-channel mean of each
image (scaled to [0, 1] by the key's declared feature) through one linear layer."""

from __future__ import annotations

import torch
from torch import nn

from evta.models.encoders import register_encoder


@register_encoder("toy-mean")
class MeanColourEncoder(nn.Module):
    def __init__(self, feature, config):
        super().__init__()
        self.scale = float(feature.scale)
        self.proj = nn.Linear(feature.channels, config.d_model)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:  # [N, H, W, C] as stored -> [N, d_model]
        return self.proj(frames.float().div(self.scale).mean(dim=(1, 2)))
