"""Module-level task functions for the executor tests (worker processes import them by name)."""
from __future__ import annotations

import os
from pathlib import Path

from schemas.errors import InputError


def square(x: int) -> int:
    """x * x."""
    return x * x


def fail_on_negative(x: int) -> int:
    """Raises an InputError naming x when x < 0."""
    if x < 0:
        raise InputError(f"item {x} is negative")
    return x + 1


def fail_first_attempt(marker_dir: str) -> str:
    """Fails on the first call (leaves a marker file), succeeds on the retry: a transient failure."""
    marker = Path(marker_dir) / "attempted"
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        raise OSError("transient: disk hiccup")
    return "ok"
