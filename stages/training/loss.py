"""Lazy triplet loss (paper eq. 4), L2 distance between unit descriptors."""
from __future__ import annotations

import torch


def lazy_triplet_loss(query: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, margin: float = 0.3) -> torch.Tensor:
    """Mean over the batch of ``max_j [m + d(q, p) - d(q, n_j)]_+`` (paper eq. 4, "lazy": only the worst negative).

    Args:
        query: (B, D) query descriptors (camera images).
        positive: (B, D) one positive per query (a depth image of the same place).
        negatives: (B, M, D) M negatives per query (depth images of other places).
        margin: m (0.3 in the paper).
    """
    d_pos = torch.linalg.vector_norm(query - positive, dim=1)  # (B,)
    d_neg = torch.linalg.vector_norm(query[:, None, :] - negatives, dim=2)  # (B, M)
    return torch.clamp(margin + d_pos[:, None] - d_neg, min=0.0).max(dim=1).values.mean()
