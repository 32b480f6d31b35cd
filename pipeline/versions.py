"""The contract versions this build reads and writes, for ``modalink --version`` and manifests."""
from __future__ import annotations

import importlib


# module -> attribute names of ContractVersion constants; modules that are absent are skipped.
_CONTRACT_MODULES = {
    "schemas.shard": ["SHARD_CONTRACT", "SHARD_SET_CONTRACT"],
    "schemas.model": ["MODEL_CONTRACT"],
    "schemas.map": ["MAP_CONTRACT", "DESCRIPTORS_CONTRACT"],
    "schemas.poses": ["POSES_CONTRACT"],
}


def schema_versions() -> dict[str, str]:
    """name -> 'MAJOR.MINOR' for every contract defined in schemas/."""
    out: dict[str, str] = {}
    for module_name, attrs in _CONTRACT_MODULES.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError:
            continue
        for attr in attrs:
            contract = getattr(module, attr, None)
            if contract is not None:
                out[contract.name] = str(contract)
    return out
