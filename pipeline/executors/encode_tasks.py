"""Batched encoding through an executor, for build-map and localize.

    from pipeline.executors import get_executor
    from pipeline.executors.encode_tasks import encode_batches
    with get_executor("ray") as ex:
        for desc in encode_batches(ex, "ws/models/tiny/model.pt", "depth", batches):
            ...   # (B, D) float32, in the order of ``batches``

``batches`` is any iterable of arrays: (B, H, W) float32 depth in metres for ``"depth"``, (B, H, W, 3)
uint8 RGB for ``"rgb"``. Local: in this process (torch already uses every core) or, with ``workers > 1``,
a process pool whose workers each load the model once. Ray: an ActorPool of :class:`EncodeWorker` actors,
one GPU each when the cluster has GPUs.
"""
from __future__ import annotations

import multiprocessing
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from typing import Iterable, Iterator

import numpy as np

from schemas.errors import ConfigError

MODALITIES = ("depth", "rgb")


class EncodeWorker:
    """Holds one loaded encoder; ``encode(modality, batch)`` -> (B, D) float32 descriptors."""

    def __init__(self, model_path: str, device: str = "cpu", threads: int = 0):
        import torch

        from pipeline.executors.storage import local_copy
        from stages.encoder.api import load_encoder

        if threads:
            torch.set_num_threads(threads)
        self._path_ctx = local_copy(str(model_path))
        local = self._path_ctx.__enter__()
        self.encoder = load_encoder(local, device=device)

    def encode(self, modality: str, batch: np.ndarray) -> np.ndarray:
        """Encode one batch of depth (metres) or RGB (uint8) images."""
        if modality == "depth":
            return self.encoder.encode_depth(batch)
        if modality == "rgb":
            return self.encoder.encode_rgb(batch)
        raise ConfigError(f"unknown modality {modality!r}; choose one of: {', '.join(MODALITIES)}")

    def checksum(self) -> str:
        """sha256 of the loaded checkpoint (to check every actor runs the same model)."""
        return self.encoder.checksum


_WORKER: EncodeWorker | None = None


def _init_worker(model_path: str, device: str, threads: int) -> None:
    global _WORKER
    _WORKER = EncodeWorker(model_path, device, threads)


def _encode_in_worker(args: tuple[str, np.ndarray]) -> np.ndarray:
    assert _WORKER is not None
    return _WORKER.encode(*args)


def encode_batches(executor, model_path: str, modality: str, batches: Iterable[np.ndarray],
                   device: str = "auto") -> Iterator[np.ndarray]:
    """Encode ``batches`` of images with the model at ``model_path`` on ``executor``; yields in order."""
    if modality not in MODALITIES:
        raise ConfigError(f"unknown modality {modality!r}; choose one of: {', '.join(MODALITIES)}")
    if executor.name == "ray":
        yield from executor.encode_batches(str(model_path), modality, batches, device=device)
        return
    workers = getattr(executor, "_workers", None) or 1
    if workers == 1:
        worker = EncodeWorker(str(model_path), "cpu" if device == "auto" else device)
        for b in batches:
            yield worker.encode(modality, b)
        return
    import os

    threads = max(1, (os.cpu_count() or 1) // workers)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(str(model_path), "cpu", threads)) as pool:
        # Bounded look-ahead (two batches per worker) keeps memory flat on a large map.
        pending: deque = deque()
        for b in batches:
            if len(pending) >= 2 * workers:
                yield pending.popleft().result()
            pending.append(pool.submit(_encode_in_worker, (modality, b)))
        while pending:
            yield pending.popleft().result()
