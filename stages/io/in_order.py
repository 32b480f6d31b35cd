"""Pipelined work with bounded memory: at most ``limit`` items in flight, results in submission order.

One helper for every producer that hands work to a pool (processes, threads, Ray actors) and consumes the
results in order: the output does not depend on timing, and memory holds ``limit`` pending items at most.
"""
from __future__ import annotations

from collections import deque
from typing import Callable, Iterable, Iterator, TypeVar

In = TypeVar("In")
Handle = TypeVar("Handle")
Out = TypeVar("Out")


def in_order(items: Iterable[In], submit: Callable[[In], Handle], result: Callable[[Handle], Out],
             limit: int, drain_on_error: bool = False) -> Iterator[Out]:
    """Yield ``result(submit(item))`` for each item, in item order, with at most ``limit`` submitted and unread.

    Args:
        items: the work, consumed lazily (a generator is read only as far as the window needs).
        submit: starts one item and returns its handle (a future, an object ref, ...).
        result: waits for a handle and returns its value (raising the item's error).
        limit: how many items may be in flight (>= 1).
        drain_on_error: when ``items`` raises (a bad input, Ctrl-C), first yield the results of the items
            already submitted, then raise: work done is kept (e.g. written for a resume), never half-used.
    """
    pending: deque = deque()
    try:
        for item in items:
            if len(pending) >= max(1, limit):
                yield result(pending.popleft())
            pending.append(submit(item))
    except BaseException:
        if drain_on_error:
            while pending:
                try:
                    value = result(pending.popleft())
                except Exception:  # noqa: BLE001 - the first error is the one to report
                    break
                yield value
        raise
    while pending:
        yield result(pending.popleft())
