"""The contract versions this build reads and writes, for ``modalink --version`` and manifests."""
from __future__ import annotations


def schema_versions() -> dict[str, str]:
    """name -> 'MAJOR.MINOR' for every contract defined in schemas/."""
    from schemas.map import DESCRIPTORS_CONTRACT, MAP_CONTRACT
    from schemas.model import MODEL_CONTRACT
    from schemas.poses import POSES_CONTRACT
    from schemas.shard import SHARD_CONTRACT, SHARD_SET_CONTRACT

    contracts = (SHARD_CONTRACT, SHARD_SET_CONTRACT, MODEL_CONTRACT, MAP_CONTRACT, DESCRIPTORS_CONTRACT, POSES_CONTRACT)
    return {c.name: str(c) for c in contracts}
