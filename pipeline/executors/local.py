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
    Executor, Item, ResultCallback, TaskResult, check_items, default_workers, error_line, worth_retrying,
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
        n = min(len(items), self._workers or default_workers(len(items)))
        if self.runs_inline(len(items)):
            return [self._run_inline(fn, name, payload, retries, on_result) for name, payload in items]
        results: dict[str, TaskResult] = {}
        attempts = {name: 0 for name, _ in items}
        payloads = dict(items)
        with ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn")) as pool:
            pending: dict[Future, str] = {}

            def submit(name: str) -> None:
                attempts[name] += 1
                pending[pool.submit(fn, payloads[name])] = name

            for name, _ in items:
                submit(name)
            while pending:
                done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
                for fut in done:
                    name = pending.pop(fut)
                    try:
                        res = TaskResult(name, True, fut.result(), attempts=attempts[name])
                    except BrokenProcessPool as exc:
                        # A worker died (killed, out of memory): the pool is unusable, no retry possible.
                        res = TaskResult(name, False, error=f"worker process died ({error_line(exc)})",
                                         attempts=attempts[name])
                    except Exception as exc:  # noqa: BLE001 -- any failure of one item is reported, not raised
                        if attempts[name] <= retries and worth_retrying(exc):
                            submit(name)
                            continue
                        res = TaskResult(name, False, error=error_line(exc), attempts=attempts[name], exc=exc)
                    results[name] = res
                    if on_result:
                        on_result(res)
        return [results[name] for name, _ in items]

    @staticmethod
    def _run_inline(fn, name, payload, retries, on_result) -> TaskResult:
        for attempt in range(1, retries + 2):
            try:
                res = TaskResult(name, True, fn(payload), attempts=attempt)
                break
            except Exception as exc:  # noqa: BLE001
                res = TaskResult(name, False, error=error_line(exc), attempts=attempt, exc=exc)
                if not worth_retrying(exc):
                    break
        if on_result:
            on_result(res)
        return res
