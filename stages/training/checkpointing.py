"""Writing a training run's state: model.pt (the checkpoint, schemas/model.py) and manifest.json beside it."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from schemas.model import MANIFEST_FILE
from stages.encoder.api import save_checkpoint
from stages.io.atomic import write_json_atomic

MANIFEST_KEYS = ("format", "version", "model_config", "train_config", "epoch", "step", "metrics", "shard_sets")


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
