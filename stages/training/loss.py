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


def info_nce_loss(query: torch.Tensor, positive: torch.Tensor, same_place: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric in-batch InfoNCE: query i's positive is positive i; the other positives are negatives.

    Args:
        query, positive: (B, D) unit descriptors (camera images, depth images of the same places).
        same_place: (B, B) bool, True where positive j lies within the negative radius of query i
            (j != i): those pairs are neither positive nor negative and are left out.
        temperature: softmax temperature on the inner products.
    """
    logits = (query @ positive.t()) / temperature
    eye = torch.eye(len(query), dtype=torch.bool, device=query.device)
    logits = logits.masked_fill(same_place & ~eye, float("-inf"))
    labels = torch.arange(len(query), device=query.device)
    return 0.5 * (torch.nn.functional.cross_entropy(logits, labels) + torch.nn.functional.cross_entropy(logits.t(), labels))
