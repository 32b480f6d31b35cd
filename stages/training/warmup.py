"""Trunk warm-up through an auxiliary pooled head, before NetVLAD and NMF take over.

Measured on the simulated town (tiny preset, 2 CPU cores, in-batch InfoNCE): trained from scratch end to
end, the NetVLAD head barely moves the loss in 90 s (ln 32 = 3.47 -> 3.40) and camera->depth recall stays
at chance, while the same trunk under a GeM-pooled linear head reaches loss 1.0 in the same time. The
NetVLAD clusters, initialised by k-means on an *untrained* trunk's features, split camera and depth
features into different clusters, and little gradient reaches the trunk to align them.

So training starts with the trunk alone under this head (generalised-mean pooling, p = 3, and a linear
projection); the camera and depth feature maps of one place become alike. Then the NMF basis and both
NetVLADs are re-initialised by k-means on the *warmed* trunk's features and the paper's head trains on top
(this head stays as an auxiliary loss). At inference only the paper's descriptor is used; this head is a
training device, saved in the checkpoint only so that ``--resume`` continues exactly.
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
