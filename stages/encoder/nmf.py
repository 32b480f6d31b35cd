"""Non-negative matrix factorisation of a feature map (paper section III-B), batch-independent.

The paper factorises the non-negative feature map ``A`` (HW x C) of an image into ``P`` (HW x K) and
``Q`` (K x C), ``A ~= P Q``, by multiplicative updates, and feeds ``P`` (K component maps) to a NetVLAD.

Design choice (why not factorise the batch): solving ``P`` and ``Q`` jointly on the stacked batch makes
an image's output depend on the other images in its batch, and the components are re-learned for every
batch, so component k means something different each time (the public reference code does this, under
``no_grad``, which also blocks the gradient). Here ``Q`` is a *learned basis*, a parameter shared by all
images and kept non-negative by a softplus, so component k means the same thing for every image and
modality. For each image, ``P`` alone is solved with the Lee-Seung multiplicative update for
``min_P ||A - P Q||_F^2, P >= 0``:

    P <- P * (A Q^T) / (P (Q Q^T) + eps)

which never increases the reconstruction error for a fixed ``Q``. The iterations are unrolled and
differentiable, so the trunk and ``Q`` are trained through them. Each image is solved independently
(batched matrix products only), so an image gives the same ``P`` alone or inside any batch.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

EPS = 1e-6


def init_p(A: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """Per-image start ``P0 = (A Q^T) / (1^T Q Q^T)``: non-negative, depends on the image alone."""
    gram_rowsum = (Q @ Q.t()).sum(dim=1)  # (K,)
    return (A @ Q.t()) / (gram_rowsum + EPS)


def solve_p(A: torch.Tensor, Q: torch.Tensor, iterations: int) -> torch.Tensor:
    """Solve ``P >= 0`` of ``A ~= P Q`` by multiplicative updates.

    Args:
        A: (B, N, C) non-negative features (N = H*W locations).
        Q: (K, C) non-negative basis.
        iterations: number of unrolled multiplicative updates.

    Returns:
        P: (B, N, K) non-negative coefficients.
    """
    AQt = A @ Q.t()  # (B, N, K)
    QQt = Q @ Q.t()  # (K, K)
    P = init_p(A, Q)
    for _ in range(iterations):
        P = P * AQt / (P @ QQt + EPS)
    return P


def reconstruction_error(A: torch.Tensor, P: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """Per-image Frobenius error ``||A - P Q||_F`` (B,)."""
    return torch.linalg.vector_norm(A - P @ Q, dim=(1, 2))


class NMF(nn.Module):
    """Feature map (B, C, H, W) >= 0 -> component maps P (B, K, H, W) with a learned basis Q (K x C)."""

    def __init__(self, channels: int, components: int = 16, iterations: int = 10):
        super().__init__()
        self.iterations = iterations
        # Raw parameter; the basis is softplus(raw) so it stays non-negative under any gradient step.
        self.basis_raw = nn.Parameter(torch.randn(components, channels) * 0.1 - 1.0)

    @property
    def basis(self) -> torch.Tensor:
        """The non-negative basis Q (K, C)."""
        return F.softplus(self.basis_raw)

    def set_basis(self, Q: torch.Tensor) -> None:
        """Initialise the basis from a non-negative (K, C) matrix (e.g. k-means centroids of features)."""
        Q = Q.to(self.basis_raw).clamp_min(1e-4)
        with torch.no_grad():
            self.basis_raw.copy_(Q + torch.log(-torch.expm1(-Q)))  # inverse softplus

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, C, H, W = x.shape
        A = x.flatten(2).transpose(1, 2).float()  # (B, HW, C)
        P = solve_p(A, self.basis.float(), self.iterations)
        return P.transpose(1, 2).reshape(B, -1, H, W).to(x.dtype)
