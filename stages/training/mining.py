"""Positives/negatives from keyframe positions, and hard-negative mining in descriptor space."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def place_neighbours(positions_m: np.ndarray, positive_radius_m: float, negative_radius_m: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """For each keyframe i: indices within ``positive_radius_m`` (i itself included) and those within
    ``negative_radius_m`` (everything else is a negative candidate). Positions (N, 3) in the world frame."""
    tree = cKDTree(positions_m)
    pos = [np.asarray(sorted(p), np.int64) for p in tree.query_ball_point(positions_m, positive_radius_m)]
    near = [np.asarray(sorted(p), np.int64) for p in tree.query_ball_point(positions_m, negative_radius_m)]
    return pos, near


def negative_candidates(n: int, near: np.ndarray) -> np.ndarray:
    """All indices in [0, n) not in ``near`` (the keyframes beyond the negative radius)."""
    mask = np.ones(n, bool)
    mask[near] = False
    return np.flatnonzero(mask)


def best_positive(query_desc: np.ndarray, db_desc: np.ndarray, positives: np.ndarray) -> int:
    """The positive whose (cached) descriptor is closest to the query's."""
    d = np.linalg.norm(db_desc[positives] - query_desc[None], axis=1)
    return int(positives[int(np.argmin(d))])


def hardest_negatives(query_desc: np.ndarray, db_desc: np.ndarray, candidates: np.ndarray, count: int) -> np.ndarray:
    """The ``count`` candidates closest to the query in descriptor space, hardest first."""
    if count <= 0 or len(candidates) == 0:
        return np.zeros(0, np.int64)
    d = np.linalg.norm(db_desc[candidates] - query_desc[None], axis=1)
    count = min(count, len(candidates))
    part = np.argpartition(d, count - 1)[:count]
    return candidates[part[np.argsort(d[part], kind="stable")]]


def pick_negatives(rng: np.random.Generator, query_desc: np.ndarray | None, db_desc: np.ndarray | None,
                   candidates: np.ndarray, count: int, hard_fraction: float) -> np.ndarray:
    """``count`` negatives: the hardest ``round(count * hard_fraction)`` from the cache, the rest random
    among the remaining candidates (with replacement only when there are too few)."""
    n_hard = int(round(count * hard_fraction)) if db_desc is not None else 0
    hard = hardest_negatives(query_desc, db_desc, candidates, n_hard) if n_hard else np.zeros(0, np.int64)
    rest = np.setdiff1d(candidates, hard, assume_unique=True)
    n_rand = count - len(hard)
    if len(rest) == 0:
        rest = candidates
    rand = rng.choice(rest, size=n_rand, replace=len(rest) < n_rand)
    return np.concatenate([hard, rand]).astype(np.int64)
