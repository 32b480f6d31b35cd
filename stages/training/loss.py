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


def info_nce_memory_loss(query: torch.Tensor, positive: torch.Tensor, same_place: torch.Tensor,
                         temperature: float, memory_query: torch.Tensor, memory_positive: torch.Tensor,
                         memory_same: torch.Tensor) -> torch.Tensor:
    """Symmetric InfoNCE whose negatives are the batch's plus a cross-batch memory's (detached) descriptors.

    Camera query i is scored against the batch's depth descriptors and ``memory_positive`` (depth
    descriptors of earlier steps); depth descriptor i against the batch's camera descriptors and
    ``memory_query``. With an empty memory this is ``info_nce_loss``.

    Args:
        query, positive, same_place, temperature: as in ``info_nce_loss``.
        memory_query, memory_positive: (M, D) camera / depth descriptors of M earlier keyframes (no grad).
        memory_same: (B, M) bool, True where memory entry m lies within the negative radius of batch
            place i: neither positive nor negative, left out.
    """
    eye = torch.eye(len(query), dtype=torch.bool, device=query.device)
    labels = torch.arange(len(query), device=query.device)
    loss = 0.0
    for q, p, mem, same in ((query, positive, memory_positive, same_place), (positive, query, memory_query, same_place.t())):
        logits = torch.cat([q @ p.t(), q @ mem.t()], dim=1) / temperature
        mask = torch.cat([same & ~eye, memory_same], dim=1)
        loss = loss + torch.nn.functional.cross_entropy(logits.masked_fill(mask, float("-inf")), labels)
    return 0.5 * loss
