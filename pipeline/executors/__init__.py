"""Executors: run the same stage functions on one machine (process pool) or on a Ray cluster.

    from pipeline.executors import get_executor
    with get_executor("ray", ray_address="auto") as ex:
        results = ex.map_tasks(fn, [("drive_a", arg_a), ("drive_b", arg_b)], retries=1)
"""
from pipeline.executors.base import EXECUTORS, Executor, TaskResult, get_executor

__all__ = ["EXECUTORS", "Executor", "TaskResult", "get_executor"]
