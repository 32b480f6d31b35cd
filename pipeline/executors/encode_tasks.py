"""Batched encoding through an executor, for build-map and localize.

:class:`PooledEncoder` looks like the encoder the map and localize stages take (``encode_depth``,
``encode_rgb``, ``descriptor_dim``, ``checksum``, ``config``) but runs the network on a pool of workers
that each load the model once:

    with get_executor("ray") as ex, PooledEncoder(ex, "ws/models/tiny/model.pt") as enc:
        d = enc.encode_depth(depth_m)                 # one call, split across the workers
        for d in enc.map("rgb", rgb_batches): ...      # pipelined: batches in flight on every worker

Local executor: the model runs in this process (torch already uses every core) or, with ``workers > 1``,
in a process pool. Ray: an ActorPool of :class:`EncodeWorker` actors, one GPU each when the cluster has
GPUs. A call is split into contiguous chunks (one per worker) and put back together in order.
"""
from __future__ import annotations

import contextlib
import multiprocessing
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Iterable, Iterator

import numpy as np

from schemas.errors import ConfigError
from stages.io.in_order import in_order

MODALITIES = ("depth", "rgb")


class EncodeWorker:
    """Holds one loaded encoder; ``encode(modality, batch)`` -> (B, D) float32 descriptors."""

    def __init__(self, model_path: str, device: str = "cpu", threads: int = 0):
        import torch

        from stages.encoder.api import load_encoder

        if threads:
            torch.set_num_threads(threads)
        self.encoder = load_encoder(_local_model(model_path), device=device)

    def encode(self, modality: str, batch: np.ndarray) -> np.ndarray:
        """Encode one batch of depth (metres) or RGB (uint8) images."""
        if modality == "depth":
            return self.encoder.encode_depth(batch)
        if modality == "rgb":
            return self.encoder.encode_rgb(batch)
        raise ConfigError(f"unknown modality {modality!r}; choose one of: {', '.join(MODALITIES)}")

    def checksum(self) -> str:
        """sha256 of the loaded checkpoint (every worker must run the same model)."""
        return self.encoder.checksum


def _local_model(model_path: str) -> str:
    """A model URI is copied once per worker process into a temp folder kept for the process's life."""
    from pipeline.executors import storage

    if not storage.is_uri(model_path):
        return model_path
    ctx = storage.local_copy(model_path)
    local = ctx.__enter__()
    _KEEP.append(ctx)
    return str(local)


_KEEP: list = []
_WORKER: EncodeWorker | None = None


def _init_worker(model_path: str, device: str, threads: int) -> None:
    global _WORKER
    _WORKER = EncodeWorker(model_path, device, threads)


def _encode_in_worker(args: tuple[str, np.ndarray]) -> np.ndarray:
    assert _WORKER is not None
    return _WORKER.encode(*args)


def _check(modality: str) -> None:
    if modality not in MODALITIES:
        raise ConfigError(f"unknown modality {modality!r}; choose one of: {', '.join(MODALITIES)}")


class EncodeProcesses:
    """Encoder workers in a local process pool: ``submit`` a batch, ``result`` waits for its future."""

    def __init__(self, model_path: str, workers: int) -> None:
        import torch

        self.workers = workers
        # This process's thread count, as on Ray's CPU actors: the same float bits as in-process.
        threads = torch.get_num_threads()
        self._pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_init_worker, initargs=(model_path, "cpu", threads))

    def checksums(self) -> set[str]:
        """Workers load the driver's own file: nothing to compare."""
        return set()

    def submit(self, modality: str, batch: np.ndarray) -> Future:
        """Start one batch on a free worker process."""
        return self._pool.submit(_encode_in_worker, (modality, batch))

    def result(self, handle: Future) -> np.ndarray:
        """Wait for one batch's descriptors."""
        return handle.result()

    def close(self, interrupted: bool = False) -> None:
        """Stop the worker processes (``interrupted``: at once, dropping the batches not done)."""
        if interrupted:
            from pipeline.executors.local import stop_workers

            stop_workers(self._pool)
        else:
            self._pool.shutdown()


class PooledEncoder:
    """An encoder whose forward passes run on the executor's workers (see module docstring)."""

    def __init__(self, executor, model_path: str, device: str = "auto", workers: int | None = None,
                 split: bool = False):
        """Args: split -- spread each call's batch over the workers (faster for one synchronous caller,
        but smaller forward batches give descriptors that differ from in-process ones in the last bits)."""
        from stages.encoder.api import load_encoder

        self.split = split
        model_path = str(model_path)
        # The driver keeps its own copy for the metadata the stages check (checksum, config, dim).
        self._local = EncodeWorker(model_path, "cpu").encoder
        self.config = self._local.config
        self.descriptor_dim = self._local.descriptor_dim
        self.checksum = self._local.checksum
        self.manifest = self._local.manifest
        # The executor's encoder workers (None: encode in this process).
        self._workers = executor.start_encoders(model_path, device, workers)
        self.workers = self._workers.workers if self._workers is not None else 1
        if self._workers is not None:
            sums = self._workers.checksums()
            if sums - {self.checksum}:
                self.close()
                raise ConfigError(f"the {executor.name} encoder workers loaded a different model than {model_path} "
                                  f"(checksums {', '.join(sorted(sums))}); give a path every node sees the same")
        elif device not in ("auto", "cpu"):
            self._local = load_encoder(model_path, device=device)

    def encode_depth(self, depth_m: np.ndarray) -> np.ndarray:
        """(B, H, W) float32 depth in metres -> (B, D) descriptors, the batch split across workers."""
        return self._encode_split("depth", np.asarray(depth_m, dtype=np.float32))

    def encode_rgb(self, rgb: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 RGB -> (B, D) descriptors, the batch split across workers."""
        return self._encode_split("rgb", np.asarray(rgb))

    def _encode_split(self, modality: str, x: np.ndarray) -> np.ndarray:
        if x.ndim == (2 if modality == "depth" else 3):
            x = x[None]
        if self.split and self.workers > 1 and len(x) > 1:
            chunks = [c for c in np.array_split(x, min(self.workers, len(x))) if len(c)]
            return np.concatenate(list(self.map(modality, chunks)))
        # Whole batch to one worker: the forward pass sees the same batch as in-process encoding, and
        # oneDNN's kernels (so the float bits) depend on the batch size.
        return next(iter(self.map(modality, [x])))

    def map(self, modality: str, batches: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
        """Encode many batches, at most two in flight per worker; yields (B, D) arrays in order."""
        _check(modality)
        if self._workers is None:
            for b in batches:
                yield self._local.encode_depth(b) if modality == "depth" else self._local.encode_rgb(b)
            return
        pool = self._workers
        yield from in_order(batches, lambda b: pool.submit(modality, b), pool.result, 2 * self.workers)

    def close(self, interrupted: bool = False) -> None:
        """Stop the workers (actors or processes; ``interrupted``: local processes at once)."""
        if self._workers is not None:
            if isinstance(self._workers, EncodeProcesses):
                self._workers.close(interrupted)
            else:
                self._workers.close()
            self._workers = None

    def __enter__(self) -> "PooledEncoder":
        return self

    def __exit__(self, exc_type, *_exc) -> None:
        self.close(interrupted=exc_type is not None and issubclass(exc_type, KeyboardInterrupt))


@contextlib.contextmanager
def executor_encoder(model_path, executor: str = "local", ray_address: str | None = None,
                     workers: int | None = None) -> Iterator[tuple[object, int]]:
    """The encoder build-map / localize use, and how many workers share each call.

    ``--executor local`` without ``--workers``: the plain in-process encoder (torch uses every core).
    Otherwise a :class:`PooledEncoder` on the process pool or Ray's actors; callers multiply their batch
    size by the worker count so each worker gets a full batch per call.

        with executor_encoder(model_path, executor, ray_address, workers) as (encoder, n):
            build_map(..., encoder=encoder, batch_size=cfg.map.batch_size * n)
    """
    from pipeline.executors.base import check_workers, get_executor
    from stages.encoder.api import load_encoder

    check_workers(workers)
    if executor == "local" and not ray_address and (workers or 1) == 1:
        yield load_encoder(model_path), 1
        return
    with get_executor(executor, ray_address, workers) as ex, PooledEncoder(ex, str(model_path), workers=workers) as enc:
        yield enc, enc.workers
