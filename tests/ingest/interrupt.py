"""An ingest stopped part-way, as a kill leaves it: the shared set-up of the resume tests."""
from __future__ import annotations

from pathlib import Path

import pytest

from stages.ingest.run import ingest_log


def interrupt_ingest(log: Path, target: Path, cfg, after_keyframes: int, rows_per_part: int = 2) -> None:
    """Ingest ``log`` into ``target`` and stop it (KeyboardInterrupt) when keyframe ``after_keyframes + 1`` is
    decoded: the parts finished before it stay in the staging folder with the progress file."""
    calls = {"n": 0}

    def stop_after() -> None:
        calls["n"] += 1
        if calls["n"] == after_keyframes + 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ingest_log(log, target, cfg, "d", on_keyframe=stop_after, rows_per_part=rows_per_part)
