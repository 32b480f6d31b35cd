"""Ray executor: one Ray task per item (one per log for ingest) and a pool of batched encoding actors.

``ray`` is an optional extra (``pip install 'modalink[ray]'``) imported only here, when ``--executor ray``
is asked for. ``address=None`` starts a local cluster with ``num_cpus`` CPUs (default: all) and shuts it
down on :meth:`close`; an address ('auto', 'ray://head:10001', 'head:6379') joins an existing cluster and
leaves it running. Workers must be able to import modalink (install it on every node, or run from a
shared checkout) and to reach the paths given: a shared filesystem mounted at the same path on every
node, or a pyarrow filesystem URI (see :mod:`pipeline.executors.storage`).
"""
from __future__ import annotations

import os
import sys
from typing import Any, Callable, Sequence

from pipeline.executors.base import Executor, Item, ResultCallback, TaskResult, check_items, error_line, plain_failure, run_items
from schemas.errors import ConfigError


def _ray():
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'modalink[ray]' (or pip install 'ray[default]')") from None
    return ray


def _cause(exc: BaseException) -> BaseException:
    """The user's exception inside a RayTaskError (so the line shows the stage's own message)."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) else exc


class RayExecutor(Executor):
    """Run items as Ray tasks on a local or existing cluster."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        ray = _ray()
        self._owns_cluster = False
        if not ray.is_initialized():
            try:
                if address:
                    ray.init(address=address, log_to_driver=False)
                else:
                    # A local cluster's workers import what this process imports (a checkout, test helpers).
                    path = os.pathsep.join(p for p in sys.path if p)
                    ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                             runtime_env={"env_vars": {"PYTHONPATH": path}})
                    self._owns_cluster = True
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = address or "a local cluster"
                raise ConfigError(f"cannot start Ray on {where} ({error_line(exc)}); check --ray-address "
                                  f"(e.g. 'auto' or 'ray://head:10001') or drop it to start a local cluster") from None
        self._ray = ray

    @property
    def workers(self) -> int:
        return max(1, int(self._ray.cluster_resources().get("CPU", 1)))

    @property
    def gpus(self) -> int:
        """GPUs in the cluster (encoding actors take one each when there are any)."""
        return int(self._ray.cluster_resources().get("GPU", 0))

    def map_tasks(self, fn: Callable[[Any], Any], items: Sequence[Item], retries: int = 1,
                  on_result: ResultCallback | None = None) -> list[TaskResult]:
        """One Ray task per item; a failed item is resubmitted ``retries`` times, then reported by name."""
        ray = self._ray
        items = check_items(items, retries)
        # Retries are counted here, not by Ray, so each failure is reported with its attempts and cause.
        remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        return run_items(items, retries, remote.remote, lambda pending: ray.wait(pending, num_returns=1)[0], ray.get,
                         on_result, failure=lambda exc: plain_failure(_cause(exc)))

    def start_encoders(self, model_path: str, device: str = "auto", workers: int | None = None):
        """Encoder actors behind an ActorPool (see :meth:`encoder_actors`), their checksums checked."""
        return EncodeActors(self, model_path, device, workers)

    def encoder_actors(self, model_path: str, device: str = "auto", actors: int | None = None) -> list:
        """Start encoder actors that each load the model once.

        With GPUs in the cluster: one GPU per actor (``num_gpus=1``), ``actors`` defaulting to the GPU count.
        On CPUs: each actor runs torch with this process's thread count, so its float results match
        in-process encoding bit for bit; ``actors`` defaults to the cluster's CPUs / that thread count.
        """
        import torch

        from pipeline.executors.encode_tasks import EncodeWorker

        gpus, cpus = self.gpus, self.workers
        threads = torch.get_num_threads()
        if gpus:
            n = actors or gpus
            opts = {"num_gpus": 1, "num_cpus": 1}
            threads = 0
        else:
            n = actors or max(1, cpus // threads)
            opts = {"num_cpus": max(1, cpus // n)}
        dev = ("cuda" if gpus else "cpu") if device == "auto" else device
        actor_cls = self._ray.remote(**opts)(EncodeWorker)
        return [actor_cls.remote(str(model_path), dev, threads) for _ in range(n)]

    def kill(self, actors: list) -> None:
        """Stop actors started by :meth:`encoder_actors`."""
        for a in actors:
            self._ray.kill(a)

    def close(self) -> None:
        """Shut down the local cluster this executor started (a joined cluster keeps running)."""
        if self._owns_cluster and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns_cluster = False


class EncodeActors:
    """Encoder actors of a :class:`RayExecutor` as one pool: ``submit`` a batch, ``result`` in submission order."""

    def __init__(self, executor: RayExecutor, model_path: str, device: str, workers: int | None) -> None:
        from ray.util import ActorPool

        self._ex = executor
        self._actors = executor.encoder_actors(model_path, device, workers)
        self.workers = len(self._actors)
        self._pool = ActorPool(self._actors)

    def checksums(self) -> set[str]:
        """The checkpoint sha256 each actor loaded."""
        return set(_ray().get([a.checksum.remote() for a in self._actors]))

    def submit(self, modality: str, batch) -> None:
        """Queue one batch on the next free actor."""
        self._pool.submit(lambda actor, b: actor.encode.remote(modality, b), batch)

    def result(self, _handle=None):
        """The next result in submission order (ActorPool keeps the order)."""
        return self._pool.get_next()

    def close(self) -> None:
        """Stop the actors."""
        self._ex.kill(self._actors)
        self._actors = []
