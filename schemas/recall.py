"""The N of recall@1 %: shared by localize (how many matches poses.parquet must hold for it) and evaluate."""
from __future__ import annotations

import math


def one_percent_n(map_keyframes: int) -> int:
    """N of recall@1 %: ``max(1, floor(M / 100 + 0.5))`` for a map of ``M`` places."""
    return max(1, int(math.floor(map_keyframes / 100.0 + 0.5)))
