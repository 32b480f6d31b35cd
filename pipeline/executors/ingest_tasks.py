"""Ingest through an executor: one task per log, the same ``ingest_log`` as the plain command.

Each task writes only its own drive folder, so tasks never touch each other's files and the bytes do not
depend on which executor (or node) ran them. A task whose shards root is a URI ingests into a local temp
folder and uploads the finished set (manifest last, see :mod:`pipeline.executors.storage`).
"""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, Callable, Sequence

from pipeline.executors import storage
from pipeline.executors.base import Executor, ResultCallback, TaskResult
from schemas.config import ModalinkConfig


def ingest_task(payload: dict[str, Any]):
    """Ingest one log (``payload``: log, drive_id, shard_dir, cfg[, on_plan, on_keyframe]) -> IngestResult."""
    from stages.ingest.run import ingest_log
    from stages.ingest.set_state import MANIFEST

    log, drive_id, shard_dir, cfg = payload["log"], payload["drive_id"], payload["shard_dir"], payload["cfg"]
    hooks = {k: payload[k] for k in ("on_plan", "on_keyframe") if payload.get(k)}
    with storage.local_copy(log) as log_path:
        if not storage.is_uri(shard_dir):
            return ingest_log(Path(log_path), Path(shard_dir), cfg, drive_id, **hooks)
        with tempfile.TemporaryDirectory(prefix="modalink-shards-") as tmp:
            local_dir = Path(tmp) / drive_id
            local_dir.mkdir()
            # The remote manifest, when present, makes a finished rerun a no-op as on a local disk.
            storage.fetch_file(storage.join(shard_dir, MANIFEST), local_dir / MANIFEST)
            # Only the manifest is local: the remote parts are checked where they are read.
            result = ingest_log(Path(log_path), local_dir, cfg, drive_id, verify_existing=False, **hooks)
            if not result.up_to_date:
                storage.publish_shard_dir(local_dir, shard_dir)
            result.shard_dir = shard_dir  # type: ignore[assignment]  # report where it now lives
            return result


def run_ingest(logs_and_ids: Sequence[tuple[str | Path, str]], shards_root: str | Path, cfg: ModalinkConfig,
               executor: Executor, retries: int = 1, on_result: ResultCallback | None = None,
               on_plan: Callable[[int], None] | None = None,
               on_keyframe: Callable[[], None] | None = None) -> list[TaskResult]:
    """Ingest each ``(log, drive_id)`` into ``<shards_root>/<drive_id>/`` on ``executor``.

    Args:
        logs_and_ids: log paths/URIs with their (unique) drive ids.
        shards_root: the workspace's shards folder, a path or a pyarrow URI.
        cfg: the run's config (the same for every log).
        executor: from :func:`pipeline.executors.get_executor`.
        retries: extra attempts for a failed log before it is reported.
        on_result: called as each log finishes (TaskResult with an IngestResult value, or an error).
        on_plan, on_keyframe: per-keyframe progress, used only when the logs run in this process.

    Returns:
        One TaskResult per log, named by drive id, in input order.
    """
    inline = executor.runs_inline(len(logs_and_ids))
    if not storage.is_uri(shards_root):
        shards_root = Path(shards_root).resolve()
    items = []
    for log, drive_id in logs_and_ids:
        # Absolute paths: a worker process or Ray node need not share this process's working directory.
        log = str(log) if storage.is_uri(log) else str(Path(log).resolve())
        payload: dict[str, Any] = {"log": log, "drive_id": drive_id,
                                   "shard_dir": storage.join(str(shards_root), drive_id), "cfg": cfg}
        if inline:
            payload.update(on_plan=on_plan, on_keyframe=on_keyframe)
        items.append((drive_id, payload))
    return executor.map_tasks(ingest_task, items, retries=retries, on_result=on_result)
