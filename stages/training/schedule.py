"""When the trunk warm-up ends and what the cosine learning rate is: by time under a budget, else by steps.

A run with ``train.max_minutes`` measures its progress in optimiser seconds (the budget is time, so a slow
CPU gets fewer steps over the same schedule); a run without one measures it in optimiser steps.
"""
from __future__ import annotations

import math

from schemas.config import TrainConfig


def warmup_over(tc: TrainConfig, train_s: float, step: int, total_steps: int) -> bool:
    """The warm-up's share is over: of the steps of all epochs, or of the time budget when one is set
    (whichever ends first, so a short run with few epochs still trains the paper's head)."""
    by_time = tc.max_minutes > 0 and train_s >= tc.warmup_fraction * tc.max_minutes * 60
    return by_time or step >= tc.warmup_fraction * total_steps


def cosine_lr(tc: TrainConfig, train_s: float, step: int, total_steps: int) -> float:
    """The cosine schedule's lr now: from ``tc.lr`` after the warm-up down to 2 % of it at the budget's end."""
    w = tc.warmup_fraction
    if tc.max_minutes > 0:
        budget = tc.max_minutes * 60
        frac = (train_s - w * budget) / max(budget * (1 - w), 1e-9)
    else:
        frac = (step - w * total_steps) / max(total_steps * (1 - w), 1e-9)
    frac = min(max(frac, 0.0), 1.0)
    return tc.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac)))
