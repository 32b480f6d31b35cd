"""The one rule for stamps of a sensor or pose stream read in log order.

A message stamped exactly like the latest one before it is a duplicate: dropped, with a warning (a
recorder that wrote it twice). A message stamped earlier than one already seen goes *backwards*: its
clock or the log is broken, and sorting it into place would silently stitch samples from different
moments together (a keyframe metres off, every later distance wrong). By default that is an error naming
the stream, the time and the count; ``source.backwards_stamps = "drop"`` drops those messages instead (a
warning, and the count in the shard manifest's ``skipped``): every message stamped later than all before
it is kept, in log order.
"""
from __future__ import annotations

import numpy as np

from schemas.errors import InputError


def stamp_order(stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Masks over stamps in log order: (kept, duplicate of the latest so far, backwards)."""
    st = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    if st.size == 0:
        empty = np.zeros(0, bool)
        return empty, empty, empty
    latest = np.maximum.accumulate(st)
    prev = np.concatenate([[np.iinfo(np.int64).min], latest[:-1]])
    return st > prev, st == prev, st < prev


def keep_in_order(stamps_ns: np.ndarray, stream: str, policy: str, skipped: dict, warnings: list[str],
                  role: str, what: str = "message") -> np.ndarray:
    """Indices (log order) of the messages to keep under the stamp rule; counts go into ``skipped``.

    Args:
        stamps_ns: the stream's stamps in the order the log holds them.
        stream: the topic (or file, frame) named in lines, e.g. ``"/odom"``.
        policy: ``"error"`` (default rule) or ``"drop"``.
        skipped, warnings: the reader's counters and warning lines, appended to.
        role: the counter prefix (``camera``, ``lidar``, ``pose``).

    Raises:
        InputError: stamps go backwards and ``policy`` is not ``"drop"``.
    """
    st = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    kept, dup, back = stamp_order(st)
    n_back = int(back.sum())
    if n_back:
        i = int(np.flatnonzero(back)[0])
        latest = int(st[:i].max())
        at_s = (latest - int(st[0])) * 1e-9  # where in the stream time first runs back
        if policy != "drop":
            raise InputError(
                f"{stream}: {n_back} {what} stamp(s) go backwards, the first at message {i}, {at_s:.3f} s into the "
                f"stream: stamp {int(st[i])} ns is {(latest - int(st[i])) * 1e-9:.4f} s before {latest} ns; fix the "
                f"log's clock, or drop them with --set source.backwards_stamps=drop")
        skipped[f"{role}_backwards_stamp"] = skipped.get(f"{role}_backwards_stamp", 0) + n_back
        warnings.append(f"{stream}: {n_back} {what}(s) stamped earlier than one before them dropped "
                        f"(the first at {at_s:.3f} s into the stream)")
    n_dup = int(dup.sum())
    if n_dup:
        skipped[f"{role}_duplicate_stamp"] = skipped.get(f"{role}_duplicate_stamp", 0) + n_dup
        warnings.append(f"{stream}: {n_dup} {what}(s) with a duplicate stamp dropped")
    return np.flatnonzero(kept)
