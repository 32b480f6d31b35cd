"""Which drives, model and index kind the next version of a map is built from (build-map's options)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.workspace import Workspace
from schemas.errors import ConfigError, InputError, WorkspaceError
from schemas.map import MapManifest


@dataclass
class MapInputs:
    """The resolved inputs of a build-map run."""

    drives: list[str]
    model: str | None  # --model as given, or CURRENT's model for an incremental change
    index_kind: str | None  # --index as given, or CURRENT's kind for an incremental change
    base: MapManifest | None  # CURRENT when the inputs were read
    base_name: Any = None  # its version (also when --rebuild repairs a CURRENT whose manifest is refused), or
    # stages.index.store.DAMAGED_CURRENT when --rebuild replaces a CURRENT that names no version


def _split(items: tuple[str, ...]) -> list[str]:
    return [d for item in items for d in item.split(",") if d]


def map_inputs(ws: Workspace, map_name: str, drives: tuple[str, ...], add: tuple[str, ...], remove: tuple[str, ...],
               model: str | None, index_kind: str | None, rebuild: bool = False,
               retrain_index: bool = False) -> MapInputs:
    """Drives of the next version: ``--drives`` (default all ingested), or CURRENT's +``add`` -``remove``.

    An incremental change (and ``--rebuild`` or ``--retrain-index`` without ``--drives``: CURRENT made
    again) keeps CURRENT's drives, model and index kind unless ``--model`` / ``--index`` say otherwise.
    """
    from stages.index.store import base_or_damaged

    wanted, add_l, remove_l = _split(drives), _split(add), _split(remove)
    # --rebuild --drives ...: a CURRENT whose manifest is refused is replaced, not read
    (_folder, base), base_name = base_or_damaged(ws.map_dir(map_name), rebuild=rebuild and bool(wanted))
    if not (add_l or remove_l or ((rebuild or retrain_index) and base is not None and not wanted)):
        return MapInputs(ws.require_drives(wanted), model, index_kind, base, base_name)
    if wanted:
        raise ConfigError("use either --drives (the whole drive list) or --add-drives / --remove-drives (changes to CURRENT), not both")
    both = sorted(set(add_l) & set(remove_l))
    if both:
        raise ConfigError(f"drive(s) {', '.join(both)} both added and removed; name each drive once")
    have = list(base.drives) if base is not None else []
    if remove_l:
        if base is None:
            raise WorkspaceError(f"map {map_name!r} has no version yet, nothing to remove; build it with `modalink build-map --name {map_name}`")
        missing = [d for d in remove_l if d not in have]
        if missing:
            raise InputError(f"drive(s) {', '.join(missing)} not in map {map_name} {base.version} (drives: {', '.join(have)}); see `modalink maps show {map_name}`")
    ws.require_drives(add_l)
    out = sorted((set(have) | set(add_l)) - set(remove_l))
    if not out:
        raise InputError(f"removing {', '.join(remove_l)} leaves map {map_name} without drives; remove the map folder instead")
    if model is None and base is not None and base.model_name in ws.model_names():
        model = base.model_name
    if index_kind is None and base is not None:
        index_kind = base.index.get("kind")
    return MapInputs(out, model, index_kind, base, base_name)


def open_input_sets(ws: Workspace, inputs: MapInputs, model_path: Path, verify_sha256: bool, rebuild: bool) -> list:
    """The drives' shard sets; parts' sha256 are checked only for drives whose rows will be encoded.

    A drive whose shard-set manifest and model are CURRENT's keeps its rows without reading a part, so
    hashing its (image-heavy) parts would make adding one drive cost as much as reading the whole fleet.
    """
    from stages.index.build import open_shard_set
    from stages.io.atomic import sha256_file

    base = inputs.base
    same_model = base is not None and not rebuild and sha256_file(model_path) == base.model_checksum
    sets = []
    for d in inputs.drives:
        s = open_shard_set(d, ws.shard_dir(d), verify_sha256=False)
        if verify_sha256 and not (same_model and base.shard_set_sha256.get(d) == s.sha256):
            s = open_shard_set(d, ws.shard_dir(d), verify_sha256=True)
        sets.append(s)
    return sets


def describe_result(map_dir: Path, version: str) -> str:
    """'3 drives, encoded: a (240 kf); reused: b, c; index trained by v0001' for the CLI's last line."""
    from stages.index.store import read_manifest

    m = read_manifest(Path(map_dir) / version)
    fresh = [d for d in m.drives if d not in set(m.reused_drives)]
    parts = [f"{m.keyframe_count} rows from {len(m.drives)} drive(s)",
             f"encoded: {', '.join(fresh) or 'none'}", f"reused: {', '.join(m.reused_drives) or 'none'}"]
    if m.index.get("kind") == "compact":
        parts.append(f"index trained by {m.index_trained_by or m.version}")
    return "; ".join(parts)
