"""The executor interface: map a function over named items, retry failures, report them by name.

An item that still fails after its retries becomes a failed :class:`TaskResult` (its name and a one-line
error) while the other items finish; nothing is raised for it. The caller decides what a failure means
(the ingest command prints each failed log and exits non-zero).
"""
from __future__ import annotations

import abc
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from schemas.errors import CalibrationError, ConfigError, InputError, ModalinkError, SchemaVersionError, WorkspaceError

EXECUTORS = ("local", "ray")

# (name, payload): the name identifies the item in results and error lines (a drive id, a batch id).
Item = tuple[str, Any]
ResultCallback = Callable[["TaskResult"], None]


@dataclass(frozen=True)
class TaskResult:
    """The outcome of one item: ``ok`` with ``value``, or not ok with ``error`` (one line)."""

    name: str
    ok: bool
    value: Any = None
    error: str = ""
    attempts: int = 1
    # The exception itself where it could be carried back (for re-raising a single log's error as is).
    exc: BaseException | None = field(default=None, compare=False, repr=False)


def error_line(exc: BaseException) -> str:
    """One line for a failed item: a ModalinkError's own message, else ``Type: message``."""
    if isinstance(exc, ModalinkError):
        return str(exc)
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


# Failures that give the same result on every attempt (a corrupt log, a bad config): never retried.
DETERMINISTIC_ERRORS = (InputError, CalibrationError, ConfigError, SchemaVersionError, WorkspaceError)


def worth_retrying(exc: BaseException) -> bool:
    """Whether another attempt could succeed: I/O hiccups and lost workers yes, input and config errors no."""
    return not isinstance(exc, DETERMINISTIC_ERRORS)


class Executor(abc.ABC):
    """Runs ``fn(payload)`` for each ``(name, payload)`` item; results come back in item order."""

    name: str = ""

    @abc.abstractmethod
    def map_tasks(self, fn: Callable[[Any], Any], items: Sequence[Item], retries: int = 1,
                  on_result: ResultCallback | None = None) -> list[TaskResult]:
        """Run ``fn`` over ``items``; each failing item is retried ``retries`` times, then reported.

        Args:
            fn: a module-level function (it is sent to worker processes).
            items: ``(name, payload)`` pairs; names should be unique.
            retries: extra attempts for a failed item (0 = no retry); deterministic errors (see
                :func:`worth_retrying`) are reported at once.
            on_result: called in this process as each item finishes (for progress lines).
        """

    @property
    @abc.abstractmethod
    def workers(self) -> int:
        """How many items can run at once."""

    def runs_inline(self, n_items: int) -> bool:
        """Whether ``n_items`` would run in this process (then payloads may carry callbacks)."""
        return False

    def start_encoders(self, model_path: str, device: str = "auto", workers: int | None = None):
        """Workers that each load the model once, for :class:`~pipeline.executors.encode_tasks.PooledEncoder`.

        The returned pool has ``workers``, ``submit(modality, batch) -> handle``, ``result(handle)`` (results
        in submission order), ``checksums()`` and ``close()``; None means: encode in this process.
        """
        return None

    def close(self) -> None:
        """Release the workers (a no-op where there is nothing to release)."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def check_items(items: Sequence[Item], retries: int) -> list[Item]:
    """Validate the item list (unique names, retries >= 0)."""
    items = list(items)
    names = [n for n, _ in items]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ConfigError(f"executor items must have unique names; repeated: {', '.join(map(str, dupes))}")
    if retries < 0:
        raise ConfigError(f"retries must be >= 0, got {retries}")
    return items


# (exception reported or None, its one-line error, whether another attempt could succeed)
Failure = tuple["BaseException | None", str, bool]


def plain_failure(exc: BaseException) -> Failure:
    """How a failed attempt is reported and whether it is retried (see :func:`worth_retrying`)."""
    return exc, error_line(exc), worth_retrying(exc)


def run_items(items: Sequence[Item], retries: int, submit: Callable[[Any], Any],
              wait_any: Callable[[list], Sequence], value_of: Callable[[Any], Any],
              on_result: ResultCallback | None = None, failure: Callable[[BaseException], Failure] = plain_failure,
              limit: int | None = None) -> list[TaskResult]:
    """The submit / wait / retry loop every executor runs; results in item order.

    Args:
        items: checked ``(name, payload)`` pairs (see :func:`check_items`).
        retries: extra attempts for an item whose failure is worth retrying.
        submit: starts one attempt of a payload, returns its handle (a future, a Ray object ref).
        wait_any: blocks until some of the pending handles are done, returns those.
        value_of: the result of a done handle (raises the attempt's error).
        failure: maps an attempt's error to what is reported (see :func:`plain_failure`).
        limit: at most this many attempts pending at once (None: every item at once; 1: one after another).
    """
    payloads = dict(items)
    attempts = {name: 0 for name, _ in items}
    waiting = [name for name, _ in items][::-1]
    pending: dict[Any, str] = {}
    results: dict[str, TaskResult] = {}

    def start(name: str) -> None:
        attempts[name] += 1
        pending[submit(payloads[name])] = name

    def fill() -> None:
        while waiting and (limit is None or len(pending) < limit):
            start(waiting.pop())

    fill()
    while pending:
        for handle in wait_any(list(pending)):
            name = pending.pop(handle)
            try:
                res = TaskResult(name, True, value_of(handle), attempts=attempts[name])
            except Exception as exc:  # noqa: BLE001 -- any failure of one item is reported, not raised
                reported, line, retry = failure(exc)
                if retry and attempts[name] <= retries:
                    start(name)
                    continue
                res = TaskResult(name, False, error=line, attempts=attempts[name], exc=reported)
            results[name] = res
            if on_result:
                on_result(res)
        fill()
    return [results[name] for name, _ in items]


def default_workers(n_items: int) -> int:
    """min(items, CPUs), at least 1."""
    return max(1, min(n_items, os.cpu_count() or 1))


def check_workers(workers: int | None) -> None:
    """``--workers`` is unset or >= 1 (ConfigError)."""
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")


def get_executor(name: str = "local", ray_address: str | None = None, workers: int | None = None) -> Executor:
    """The executor called ``name``: 'local' (process pool) or 'ray' (``ray_address`` or a local cluster).

    Args:
        name: 'local' or 'ray'.
        ray_address: an existing cluster ('auto', 'ray://host:10001', 'host:6379'); None starts a local one.
        workers: local processes / local Ray CPUs (default: the CPU count; local also caps it at the items).
    """
    check_workers(workers)
    if name == "local":
        if ray_address:
            raise ConfigError("--ray-address needs --executor ray")
        from pipeline.executors.local import LocalExecutor

        return LocalExecutor(workers)
    if name == "ray":
        from pipeline.executors.ray_executor import RayExecutor

        return RayExecutor(address=ray_address, num_cpus=workers)
    raise ConfigError(f"unknown executor {name!r}; choose one of: {', '.join(EXECUTORS)}")
