"""How distinct a query's best match is: the margin of its score over the best match somewhere else.

A drive that leaves the mapped streets still gets a best match for every image; a user needs to know
which estimates to trust. The margin is

    margin = s_1 - max { s_k : |p_k - p_1| > radius }

over the query's ranked list (scores s, map positions p, best first): how much better the best place
scores than the best *other* place. Matches within ``radius`` of the best are the same place seen from a
neighbouring keyframe or through another view, so they are not rivals. A query whose whole list lies
within the radius gets ``s_1 - s_K`` (a lower bound: the list ran out before a rival did).

The margin is in the units of the scores it is taken from: cosine for a per-image search, the sequence
smoother's max-marginal (evidence units, one query's evidence at most 1) for a smoothed estimate, so a
threshold on one does not carry over to the other. ``evaluate`` turns it into precision-recall figures.
"""
from __future__ import annotations

import numpy as np


def match_margins(positions: np.ndarray, scores: np.ndarray, ids: np.ndarray, radius_m: float) -> np.ndarray:
    """(Q,) float64 margins of ranked lists ``scores``/``ids`` (Q, K; ids -1 = no result, best first).

    Args:
        positions: (N, 3) map row positions (metres, map frame).
        radius_m: matches at most this far (horizontally) from the best one are the same place.

    Returns NaN for a query with no result; 0 for a list of one match.
    """
    ids = np.asarray(ids)
    scores = np.asarray(scores, np.float64)
    Q = len(ids)
    out = np.full(Q, np.nan)
    if Q == 0 or ids.shape[1] == 0:
        return out
    valid = ids >= 0
    has = valid[:, 0]
    xy = np.asarray(positions, np.float64)[np.maximum(ids, 0), :2]  # (Q, K, 2)
    far = valid & (np.linalg.norm(xy - xy[:, :1], axis=2) > radius_m)
    first_far = np.where(far.any(axis=1), far.argmax(axis=1), -1)
    last_valid = valid.shape[1] - 1 - valid[:, ::-1].argmax(axis=1)
    rival = np.where(first_far >= 0, first_far, last_valid)
    rows = np.arange(Q)
    out[has] = scores[rows[has], 0] - scores[rows[has], rival[has]]
    return out
