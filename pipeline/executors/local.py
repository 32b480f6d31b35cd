"""Local executor: a ``concurrent.futures`` process pool on this machine.

Workers are started with the 'spawn' method: forking a process that already loaded torch or faiss can
deadlock on their thread pools, and spawn behaves the same on every OS.
"""
from __future__ import annotations

import multiprocessing
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Sequence

from pipeline.executors.base import (
    Executor, Failure, Item, ResultCallback, TaskResult, check_items, default_workers, error_line, plain_failure,
    run_items,
)


class LocalExecutor(Executor):
    """Process pool over items; ``workers`` default = min(len(items), os.cpu_count())."""

    name = "local"

    def __init__(self, workers: int | None = None):
        self._workers = workers

    @property
    def workers(self) -> int:
        return self._workers or default_workers(1 << 30)

    def runs_inline(self, n_items: int) -> bool:
        """One worker (or one item): no pool is started, items run in this process."""
        return min(n_items, self._workers or default_workers(n_items)) <= 1

    def map_tasks(self, fn: Callable[[Any], Any], items: Sequence[Item], retries: int = 1,
                  on_result: ResultCallback | None = None) -> list[TaskResult]:
        """Run ``fn`` over ``items`` in worker processes (in this process when one worker suffices)."""
        items = check_items(items, retries)
        if not items:
            return []
        if self.runs_inline(len(items)):
            # One attempt at a time in this process: each handle is already done when submit returns.
            return run_items(items, retries, lambda payload: _run_here(fn, payload), lambda done: done,
                             Future.result, on_result, limit=1)
        n = min(len(items), self._workers or default_workers(len(items)))
        with ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn")) as pool:
            try:
                return run_items(items, retries, lambda payload: pool.submit(fn, payload),
                                 lambda pending: wait(pending, return_when=FIRST_COMPLETED)[0], Future.result,
                                 on_result, failure=_pool_failure)
            except BaseException:  # Ctrl-C, SIGTERM (pipeline/cli.py): no worker may outlive the command
                stop_workers(pool)
                raise

    def start_encoders(self, model_path: str, device: str = "auto", workers: int | None = None):
        """A process pool of encoder workers (see :class:`EncodeProcesses`), or None for in-process encoding."""
        from pipeline.executors.encode_tasks import EncodeProcesses

        n = workers or self._workers or 1
        return EncodeProcesses(model_path, n) if n > 1 else None


def stop_workers(pool: ProcessPoolExecutor) -> None:
    """Terminate a pool's worker processes and drop its queued tasks. A worker left running would go on
    writing (and holding a drive's lock) after the command is gone; the pool has no public way to stop
    its processes, so they are reached through its process table."""
    for proc in list(getattr(pool, "_processes", {}).values()):
        proc.terminate()
    pool.shutdown(wait=True, cancel_futures=True)


def _run_here(fn: Callable[[Any], Any], payload: Any) -> Future:
    """``fn(payload)`` run now, as a done future (its value or its exception)."""
    fut: Future = Future()
    try:
        fut.set_result(fn(payload))
    except Exception as exc:  # noqa: BLE001 -- reported by run_items like a worker's failure
        fut.set_exception(exc)
    return fut


def _pool_failure(exc: BaseException) -> Failure:
    if isinstance(exc, BrokenProcessPool):
        # A worker died (killed, out of memory): the pool is unusable, no retry possible.
        return None, f"worker process died ({error_line(exc)})", False
    return plain_failure(exc)
