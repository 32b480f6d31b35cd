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


def count_and_fail(payload: tuple[str, str]) -> str:
    """Leaves one marker file per attempt, then raises the error class named in ``payload``."""
    marker_dir, kind = payload
    Path(marker_dir, f"attempt-{os.getpid()}-{len(list(Path(marker_dir).iterdir()))}").write_text("")
    from schemas import errors

    cls = OSError if kind == "os" else getattr(errors, kind)
    raise cls(f"{kind} failure")


def die_first_attempt(marker_dir: str) -> str:
    """The worker process dies on the first call (a lost worker), succeeds on the retry."""
    marker = Path(marker_dir) / "died"
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        os._exit(1)
    return "ok"
