"""Executor scaling: ingest of a few short simulated logs with 1 vs 2 workers (Ray and the local pool).

The executors live in ``pipeline/`` (this floor cannot import it), so the caller passes
``make_executor(name, workers)``; this module owns the workload and the timing. Cluster start-up is not
timed (a fleet keeps its cluster up); each run writes into a fresh shard folder so none is a no-op.
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any, Callable

from schemas.config import ModalinkConfig


def ingest_one(payload: dict) -> int:
    """One executor task: ingest one log; returns its keyframe count."""
    from stages.ingest.run import ingest_log

    res = ingest_log(Path(payload["log"]), Path(payload["shard_dir"]), payload["cfg"], payload["drive_id"])
    return res.keyframes


def warm_up(_payload: Any = None) -> bool:
    """A task that only imports the ingest stage (so timed runs do not pay first-import costs)."""
    import stages.ingest.run  # noqa: F401

    return True


def simulated_logs(out_dir: Path, n_logs: int = 4, seconds: float = 4.0, width: int = 621, height: int = 188) -> list[Path]:
    """``n_logs`` short simulated drives (town 0, drives 0..n-1) as MCAP; reused when already there."""
    from stages.simulate.drive import SimulateConfig, simulate_drive

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    logs = []
    for k in range(n_logs):
        path = out_dir / f"bench-drive-{k}-{seconds:g}s-{width}x{height}.mcap"
        if not path.is_file():
            simulate_drive(SimulateConfig(town=0, drive=k, seconds=seconds, width=width, height=height).validate(), path)
        logs.append(path)
    return logs


def scaling_figures(make_executor: Callable[[str, int], Any], logs: list[Path], cfg: ModalinkConfig, work_dir: Path,
                    executors: tuple[str, ...] = ("ray", "local"), workers: tuple[int, ...] = (1, 2)) -> dict:
    """Wall time of ingesting ``logs`` on each executor with each worker count; speed-up vs 1 worker.

    Args:
        make_executor: ``(name, workers) -> Executor`` (``pipeline.executors.get_executor``); closed after use.
        logs: the workload (e.g. from :func:`simulated_logs`).
    """
    work_dir = Path(work_dir)
    out: dict[str, Any] = {"logs": len(logs), "log_mb": sum(p.stat().st_size for p in logs) / 1e6}
    for name in executors:
        runs: dict[str, Any] = {}
        for n in workers:
            t0 = time.perf_counter()
            ex = make_executor(name, n)
            start_s = time.perf_counter() - t0
            root = work_dir / f"{name}-{n}"
            shutil.rmtree(root, ignore_errors=True)
            items = [(f"d{k}", {"log": str(p), "shard_dir": str(root / f"d{k}"), "cfg": cfg, "drive_id": f"d{k}"})
                     for k, p in enumerate(logs)]
            try:
                # Warm the workers' imports (Ray keeps its workers; a local pool is made per call, so its
                # process start and imports stay in the timed run).
                ex.map_tasks(warm_up, [(f"w{k}", None) for k in range(n)], retries=0)
                t = time.perf_counter()
                results = ex.map_tasks(ingest_one, items, retries=0)
                wall = time.perf_counter() - t
            finally:
                ex.close()
            failed = [r.name + ": " + r.error for r in results if not r.ok]
            kf = sum(r.value for r in results if r.ok)
            runs[f"workers_{n}"] = {"wall_s": wall, "keyframes": kf, "keyframes_per_s": kf / max(wall, 1e-9),
                                    "startup_s": start_s, **({"failed": failed} if failed else {})}
            shutil.rmtree(root, ignore_errors=True)
        if len(workers) >= 2:
            a, b = runs[f"workers_{workers[0]}"]["wall_s"], runs[f"workers_{workers[1]}"]["wall_s"]
            runs[f"speedup_{workers[1]}_vs_{workers[0]}"] = a / max(b, 1e-9)
        out[name] = runs
    return out
