"""A GeM-pooled global descriptor of the trunk's feature map: generalised-mean pooling, then a linear map.

Training uses it to warm the trunk up before NetVLAD and NMF take over (stages/training/warmup.py). With
``model.pooled_weight > 0`` it also becomes part of the descriptor, appended to the paper's two NetVLADs
(``ModaLinkNet.head``): it pools the whole feature map into one vector, so it keeps what a camera image and
a depth image of one place share at the scale of the whole view, where NetVLAD's residuals keep local
structure.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class PooledHead(nn.Module):
    """(B, C, H, W) >= 0 -> (B, dim) unit vectors: GeM pooling (p = 3) then a linear projection."""

    def __init__(self, channels: int, dim: int = 256, p: float = 3.0):
        super().__init__()
        self.p = p
        self.proj = nn.Linear(channels, dim)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        g = feats.float().clamp(min=1e-6).pow(self.p).mean(dim=(2, 3)).pow(1.0 / self.p)
        return F.normalize(self.proj(g), dim=1)
