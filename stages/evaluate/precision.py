"""Precision-recall of localization when estimates are kept only above a confidence (the ``margin``).

Why: a drive that leaves the mapped streets still gets a best match for every image. A user keeps the
estimates they can trust and drops the rest, so what matters is how many correct estimates survive
at a given precision. The protocol is the place-recognition one (as in the VPR benchmarks'
precision-recall curves), with every query counted:

- queries are ranked by confidence, highest first; keeping the top n accepts their estimates;
- an accepted estimate is a true positive when it lies within the threshold of the ground truth;
  any other accepted estimate is a false positive, *including every query with no map place within the
  threshold* (off the map: whatever it matched is wrong);
- precision = TP / accepted, recall = TP / evaluable queries (those with a map place within the
  threshold: the most that can be right).

Reported: average precision (the area under the precision-recall curve, step-wise: the mean over the
evaluable queries of the precision at each true positive's rank, 0 for those never matched right) and the
largest recall at precision >= 90 / 95 / 99 %.
"""
from __future__ import annotations

import numpy as np

PRECISION_LEVELS = (0.90, 0.95, 0.99)


def precision_recall(confidence: np.ndarray, correct: np.ndarray, n_evaluable: int) -> dict | None:
    """AP and recall at fixed precisions of queries ranked by ``confidence``; None without confidences.

    Args:
        confidence: (Q,) higher = more trusted; NaN = no confidence (such queries are never accepted).
        correct: (Q,) bool, the estimate is within the threshold of the ground truth.
        n_evaluable: queries with a map place within the threshold (the recall's denominator).
    """
    conf = np.asarray(confidence, np.float64)
    ok = np.asarray(correct, bool)
    has = np.isfinite(conf)
    if not has.any() or n_evaluable <= 0:
        return None
    # ties are accepted together: rank by confidence, evaluate only at the last of each tie group
    order = np.argsort(-conf[has], kind="stable")
    c, hit = conf[has][order], ok[has][order]
    tp = np.cumsum(hit)
    accepted = np.arange(1, len(c) + 1)
    last = np.r_[c[1:] != c[:-1], True]
    precision, recall = tp[last] / accepted[last], tp[last] / n_evaluable
    # step-wise AP: each tie group's new true positives at the group's precision
    new_tp = np.diff(np.r_[0, tp[last]])
    ap = float((new_tp * precision).sum() / n_evaluable)
    out = {"ap": ap, "accepted_max": int(has.sum())}
    for p in PRECISION_LEVELS:
        keep = precision >= p
        out[f"recall_at_p{round(p * 100)}"] = float(recall[keep].max()) if keep.any() else 0.0
    return out
