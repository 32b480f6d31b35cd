"""Trunk warm-up through an auxiliary pooled head, before NetVLAD and NMF take over.

Measured on the simulated town (tiny preset, 2 CPU cores, in-batch InfoNCE): trained from scratch end to
end, the NetVLAD head barely moves the loss in 90 s (ln 32 = 3.47 -> 3.40) and camera->depth recall stays
at chance, while the same trunk under a GeM-pooled linear head reaches loss 1.0 in the same time. The
NetVLAD clusters, initialised by k-means on an *untrained* trunk's features, split camera and depth
features into different clusters, and little gradient reaches the trunk to align them.

So training starts with the trunk alone under this head (generalised-mean pooling, p = 3, and a linear
projection); the camera and depth feature maps of one place become alike. Then the NMF basis and both
NetVLADs are re-initialised by k-means on the *warmed* trunk's features and the paper's head trains on top
(this head stays as an auxiliary loss). With ``model.pooled_weight = 0`` (the paper preset) it is a training
device only, saved in the checkpoint so that ``--resume`` continues exactly; with a weight above 0 (the
tiny preset) the network owns it and its vector is part of the descriptor (stages/encoder/pooled.py).
"""
from __future__ import annotations

from stages.encoder.pooled import PooledHead

__all__ = ["PooledHead"]
