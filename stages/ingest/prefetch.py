"""Run an iterator on a background thread, a bounded number of items ahead of its consumer.

Ingest reads and decodes each keyframe's image and cloud (chunk decompression, CRC, deserialisation,
decoding) on one thread while the FoV transform runs on a pool and the shard parts are written on the
caller's thread; with the reading on a thread of its own, a part write no longer stops it. zstd, zlib's
CRC and numpy release the GIL for their large operations, so the threads overlap on a multi-core machine.

Items come out in the iterator's order; an exception the iterator raises is raised in the consumer, at
its place in the sequence. :meth:`Prefetch.close` stops the producer (it finishes the item it is on)
and waits for it, so the source can be closed safely afterwards.
"""
from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from typing import Generic, TypeVar

T = TypeVar("T")

_DONE = object()


class Prefetch(Generic[T]):
    """Iterate ``source`` on a daemon thread, at most ``depth`` items ahead; use as an iterator, then close()."""

    def __init__(self, source: Iterable[T], depth: int = 2) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
        self._stop = threading.Event()
        self._finished = False
        self._thread = threading.Thread(target=self._produce, args=(iter(source),), name="ingest-read", daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        # Blocks while the consumer is `depth` items behind; gives up when the consumer has closed.
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _produce(self, it: Iterator[T]) -> None:
        try:
            for item in it:
                if not self._put((item, None)):
                    break
            else:
                self._put((_DONE, None))
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, raised there
            self._put((_DONE, exc))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()  # a generator source is closed on the thread that ran it

    def __iter__(self) -> Prefetch[T]:
        return self

    def __next__(self) -> T:
        if self._finished:
            raise StopIteration
        item, exc = self._queue.get()
        if item is _DONE:
            self._finished = True
            self._thread.join()
            if exc is not None:
                raise exc
            raise StopIteration
        return item

    def close(self) -> None:
        """Stop the producer and wait for it (idempotent)."""
        self._finished = True
        self._stop.set()
        while self._thread.is_alive():
            try:  # unblock a producer waiting on a full queue
                self._queue.get(timeout=0.05)
            except queue.Empty:
                pass
        self._thread.join()
