"""Writing a training run's state: model.pt (the checkpoint, schemas/model.py) and manifest.json beside it."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from schemas.model import MANIFEST_FILE, MODEL_CONTRACT
from stages.encoder.api import save_checkpoint
from stages.encoder.model import config_to_dict
from stages.io.atomic import write_json_atomic

MANIFEST_KEYS = ("format", "version", "model_config", "train_config", "epoch", "step", "metrics", "shard_sets")


def training_checkpoint(trainer) -> dict[str, Any]:
    """The checkpoint dict (schemas/model.py) of a ``Trainer``'s current state: weights, optimiser and
    schedule, counters, history and warm-up state, all that ``--resume`` needs to continue exactly."""
    t = trainer
    aux = {k: v.detach().cpu() for k, v in t.aux.state_dict().items()} if t.aux is not None else {}
    return {
        "format": MODEL_CONTRACT.name,
        "version": str(MODEL_CONTRACT),
        "model_config": config_to_dict(t.mc),
        "train_config": config_to_dict(t.tc),
        "state_dict": {k: v.detach().cpu() for k, v in t.net.state_dict().items()},
        "epoch": t.epoch,
        "step": t.step,
        "optimizer": t.opt.state_dict(),
        "scheduler": t.sched.state_dict(),
        "metrics": {"history": t.history, "init": t.init_info,
                    "recall_at_1": t.history[-1]["recall_at_1"] if t.history else None},
        "shard_sets": t.shard_sets,
        "rng": {"seed": t.tc.seed},
        "warmup": {"done": t.warm_done, "train_s": t.train_s, "elapsed_s": t.elapsed_s, "aux_state": aux},
    }


def save_model(out_path: Path, ckpt: dict[str, Any], descriptor_dim: int, keyframes: dict[str, int]) -> str:
    """Write ``ckpt`` to ``out_path`` and its manifest (the checkpoint without the tensors), both atomically;
    returns the checkpoint's sha256 (recorded in the manifest, checked when the model loads)."""
    checksum = save_checkpoint(Path(out_path), ckpt)
    manifest = {k: ckpt[k] for k in MANIFEST_KEYS}
    manifest.update(checksum=checksum, file=Path(out_path).name, descriptor_dim=int(descriptor_dim), keyframes=keyframes)
    write_json_atomic(Path(out_path).parent / MANIFEST_FILE, json_safe(manifest))
    return checksum


def json_safe(obj: Any) -> Any:
    """``obj`` with dict keys as strings, tuples as lists and non-finite floats as None (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
