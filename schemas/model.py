"""The encoder checkpoint contract: a plain dict saved with ``torch.save`` and read with ``weights_only=True``.

Layout of ``<workspace>/models/<name>/``: ``model.pt`` (the checkpoint dict below) and ``manifest.json``
(the same metadata without tensors, plus the checkpoint's sha256).

Checkpoint keys (only tensors and primitive containers, so the safe unpickler loads it):

- ``format``: ``"modalink.model"``; ``version``: ``"MAJOR.MINOR"`` of :data:`MODEL_CONTRACT`.
- ``model_config``: ``dataclasses.asdict(ModelConfig)`` (tuples as lists); rebuilds the network.
- ``train_config``: ``dataclasses.asdict(TrainConfig)``.
- ``state_dict``: the network's parameters and buffers (torchvision-compatible backbone keys).
- ``epoch``: epochs completed; ``step``: optimiser steps done.
- ``optimizer`` / ``scheduler``: their ``state_dict()`` (for ``--resume``; may be empty dicts).
- ``metrics``: ``{"history": [per-epoch dicts], ...}`` (loss, recall@1, images/s).
- ``shard_sets``: ``[{"drive_id", "rows", "manifest_sha256"}]`` the model was trained on.
- ``rng``: RNG states for reproducible resume (torch ByteTensor + numpy state as primitives).

Version history:
    1.0 -- first version.
    2.0 -- ``model_config.pooled_weight`` / ``pooled_dim``: a GeM-pooled vector appended to the descriptor
           (``state_dict`` gains ``pooled.proj.*``). A 1.x reader would drop it and encode other
           descriptors, so the major goes up; 1.x checkpoints read as ``pooled_weight = 0``.
"""
from __future__ import annotations

from schemas.versioning import ContractVersion

MODEL_CONTRACT = ContractVersion("modalink.model", 2, 0)

MODEL_FILE = "model.pt"
MANIFEST_FILE = "manifest.json"

CHECKPOINT_KEYS = (
    "format", "version", "model_config", "train_config", "state_dict", "epoch", "step",
    "optimizer", "scheduler", "metrics", "shard_sets", "rng",
)
REQUIRED_KEYS = ("format", "version", "model_config", "state_dict")
