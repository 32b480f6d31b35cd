"""The train stage as one call: config and paths in, a result naming what it wrote.

``train(cfg, TrainPaths(...))`` verifies each drive's shard set against its manifest, trains (or resumes)
the encoder that ``cfg.model`` / ``cfg.train`` describe and writes ``model.pt`` and ``manifest.json``
beside it after every epoch (stages/training/loop.py). Reports through callbacks; never prints.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

from schemas.config import ModalinkConfig
from schemas.errors import WorkspaceError
from schemas.model import MANIFEST_FILE

Callback = Callable[[dict], None]


@dataclass(frozen=True)
class TrainPaths:
    """What the stage reads and writes."""

    shard_sets: tuple[tuple[str, Path], ...]  # (drive id, its shard folder <workspace>/shards/<drive>)
    out: Path  # model.pt (manifest.json is written beside it)
    backbone_weights: Path | None = None  # torchvision resnet34 ImageNet state_dict for the trunk


@dataclass
class TrainStart:
    """What a run is about to do (``on_start``)."""

    train_keyframes: int
    val_keyframes: int
    device: str
    resumed_at_epoch: int | None  # None: a new model
    steps: int  # optimiser steps left to the configured epochs
    warnings: list[str] = field(default_factory=list)  # from the shard sets
    compute: str = ""  # how the trunk runs, e.g. "fp32, channels_last, 2 threads"


@dataclass
class TrainResult:
    """What ``train`` wrote (nothing when ``nothing_to_do`` says why)."""

    model: Path
    manifest: Path
    epochs: int  # epochs done in total
    history: list[dict] = field(default_factory=list)  # per epoch: loss, recall_at_1 (NaN: not validated), images_per_s, ...
    train_keyframes: int = 0
    val_keyframes: int = 0
    nothing_to_do: str | None = None  # "trained": every epoch done; "budget": the max_minutes budget is spent
    warnings: list[str] = field(default_factory=list)  # from the shard sets

    @property
    def last_recall_at_1(self) -> float:
        """The last validated recall@1 (NaN when none was)."""
        vals = [h["recall_at_1"] for h in self.history if h.get("recall_at_1") == h.get("recall_at_1")]
        return float(vals[-1]) if vals else float("nan")


def train(cfg: ModalinkConfig, paths: TrainPaths, resume: bool = False, verify_sha256: bool = True,
          on_start: Callable[[TrainStart], None] | None = None, on_step: Callback | None = None,
          on_epoch: Callback | None = None) -> TrainResult:
    """Train ``cfg``'s encoder on ``paths.shard_sets`` into ``paths.out`` (``resume``: continue it).

    ``verify_sha256=False`` checks the shard parts' names, row counts and sizes only (huge sets).
    ``on_step`` / ``on_epoch`` receive the loop's per-step and per-epoch records (stages/training/loop.py).
    """
    from stages.shards.verify import verify_shard_set

    parts, sets, warnings = [], [], []
    for drive, folder in paths.shard_sets:
        v = verify_shard_set(Path(folder), drive, check_sha256=verify_sha256)
        warnings.extend(v.warnings)
        parts.extend(v.parts)
        sets.append({"drive_id": drive, "parts": len(v.parts), "manifest_sha256": v.manifest_sha256})
    out = Path(paths.out)
    with model_writer_lock(out):
        return _train_locked(cfg, out, parts, sets, warnings, paths, resume, on_start, on_step, on_epoch)


@contextlib.contextmanager
def model_writer_lock(out: Path) -> Iterator[None]:
    """Hold the exclusive lock of the model ``out`` for one training (released by the OS if it dies).

    Two trainings into one model would interleave their checkpoints and manifests, and each would say it
    wrote the model; the second is refused (WorkspaceError, exit 6).
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    lock = out.parent / f".{out.name}.lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise WorkspaceError(f"{out}: another train is writing this model now ({lock}); wait for it to finish, "
                                 "or train into another --name") from None
        yield
    finally:
        os.close(fd)


def _train_locked(cfg, out, parts, sets, warnings, paths, resume, on_start, on_step, on_epoch) -> TrainResult:
    from stages.training.loop import Trainer

    trainer = Trainer(parts, cfg, out, resume=resume, backbone_weights=paths.backbone_weights, shard_sets=sets)
    result = TrainResult(out, out.parent / MANIFEST_FILE, trainer.epoch, list(trainer.history),
                         len(trainer.train_idx), len(trainer.val_idx), warnings=warnings)
    if trainer.epoch >= cfg.train.epochs or trainer.budget_spent:
        result.nothing_to_do = "trained" if trainer.epoch >= cfg.train.epochs else "budget"
        if trainer.manifest_behind:  # a stopped run saved its last epoch but not the manifest: write the pair
            trainer.save()
        return result
    if on_start:
        on_start(TrainStart(len(trainer.train_idx), len(trainer.val_idx), str(trainer.device),
                            trainer.epoch if trainer.resumed else None,
                            (cfg.train.epochs - trainer.epoch) * trainer.steps_per_epoch, list(warnings),
                            trainer.compute))
    run = trainer.run(on_step=on_step, on_epoch=on_epoch)
    result.epochs, result.history = int(run["epochs"]), list(run["history"])
    return result
