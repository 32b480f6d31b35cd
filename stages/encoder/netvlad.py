"""NetVLAD aggregation (Arandjelovic et al.), vectorised over clusters, with k-means initialisation.

Local descriptors x_i (L2-normalised per location) are softly assigned to K clusters,
a_k(x_i) = softmax_k(w_k . x_i + b_k); the VLAD block of cluster k is V_k = sum_i a_k(x_i) (x_i - c_k).
Each block is L2-normalised (intra-normalisation), then the flattened vector is L2-normalised.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class NetVLAD(nn.Module):
    """(B, D, H, W) -> (B, K*D) intra- and L2-normalised VLAD descriptor."""

    def __init__(self, dim: int, clusters: int = 64):
        super().__init__()
        self.dim = dim
        self.clusters = clusters
        self.assign = nn.Conv2d(dim, clusters, 1, bias=True)
        self.centroids = nn.Parameter(F.normalize(torch.rand(clusters, dim), dim=1))
        self.init_from_centroids(self.centroids.detach().clone(), alpha=10.0)

    @property
    def out_dim(self) -> int:
        return self.dim * self.clusters

    def init_from_centroids(self, centroids: torch.Tensor, alpha: float) -> None:
        """Set centroids c_k and the assignment so a_k ~ softmax(-alpha ||x - c_k||^2): w = 2 alpha c, b = -alpha ||c||^2."""
        c = centroids.to(self.centroids)
        with torch.no_grad():
            self.centroids.copy_(c)
            self.assign.weight.copy_((2.0 * alpha * c)[:, :, None, None])
            self.assign.bias.copy_(-alpha * (c * c).sum(dim=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.normalize(x.float(), dim=1)
        soft = F.softmax(F.conv2d(x, self.assign.weight.float(), self.assign.bias.float()), dim=1)
        soft = soft.flatten(2)  # (B, K, N)
        feats = x.flatten(2)  # (B, D, N)
        vlad = soft @ feats.transpose(1, 2) - soft.sum(dim=2, keepdim=True) * self.centroids.float()[None]  # (B, K, D)
        vlad = F.normalize(vlad, dim=2)  # intra-normalisation
        return F.normalize(vlad.flatten(1), dim=1)


def alpha_from_features(feats: torch.Tensor, centroids: torch.Tensor, ratio: float = 100.0) -> float:
    """Choose alpha so that, on average, the nearest centroid gets ``ratio`` x the weight of the second.

    NetVLAD's initialisation: alpha = ln(ratio) / mean(d2^2 - d1^2) over sample descriptors, where d1, d2
    are the distances to the nearest and second-nearest centroid (features and centroids L2-normalised).
    """
    d2 = torch.cdist(F.normalize(feats.float(), dim=1), centroids.float()) ** 2
    two = torch.topk(d2, 2, dim=1, largest=False).values
    gap = (two[:, 1] - two[:, 0]).mean().item()
    return math.log(ratio) / max(gap, 1e-6)
