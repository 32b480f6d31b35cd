"""build-map: encode every keyframe's completed depth image and publish a new immutable map version."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, is_dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol

import numpy as np

from schemas.config import FovConfig
from schemas.errors import InputError
from schemas.map import MANIFEST_NAME, MapManifest
from stages.encoder.api import encode_batches
from stages.index.faiss_index import plan_index, spec_dict
from stages.index.georef import map_georef
from stages.index.incremental import drive_added, drive_reuse_key, plan_reuse, plan_trained_index
from stages.index.version_writer import Reservoir, write_compact, write_rows
from stages.index.layout import verify_files
from stages.index.store import (ANY_PARENT, PublishResult, base_or_damaged, find_version, fingerprint,
                                publish_version, read_manifest)
from stages.index.view_jitter import pooled_descriptors, render_offsets
from stages.index.view_render import EmptyShare, empty_view_warnings, fov_config, iter_view_batches
from stages.shards.reader import open_part
from stages.shards.verify import verify_shard_set

SHARD_SET_MANIFEST = "manifest.json"


class DescriptorModel(Protocol):
    """What build-map and localize need from an encoder (``stages.encoder.api.Encoder`` is one)."""

    checksum: str
    descriptor_dim: int
    config: Any  # ModelConfig

    def encode_depth(self, depth_m: np.ndarray) -> np.ndarray:
        """(B, H, W) float32 metres (0 = empty) -> (B, D) float32, L2-normalised."""

    def encode_rgb(self, rgb: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 -> (B, D) float32, L2-normalised."""


@dataclass
class ShardSet:
    """One ingested drive: its shard folder and the bytes' hash and content of its manifest."""

    drive: str
    folder: Path
    manifest: dict[str, Any]
    sha256: str
    parts: list[Path] = field(default_factory=list)  # exactly the parts the manifest lists, verified
    warnings: list[str] = field(default_factory=list)


def open_shard_set(drive: str, folder: Path, verify_sha256: bool = True) -> ShardSet:
    """Verify ``<folder>`` against its manifest (see :mod:`stages.shards.verify`); the drive's fingerprint
    is the sha256 of the manifest's bytes."""
    v = verify_shard_set(Path(folder), drive, check_sha256=verify_sha256)
    return ShardSet(drive=drive, folder=Path(folder), manifest=v.manifest, sha256=v.manifest_sha256,
                    parts=v.parts, warnings=v.warnings)


def shard_rows(parts: list[Path]) -> int:
    """Keyframes of a drive's shard parts, from their Parquet footers (no column is read)."""
    if not parts:
        raise InputError("no shard parts to read; run `modalink ingest` first")
    return sum(open_part(p).metadata.num_rows for p in parts)


def _config_dict(cfg: Any) -> dict[str, Any]:
    if is_dataclass(cfg):
        return json.loads(json.dumps(asdict(cfg)))  # tuples -> lists
    return dict(cfg or {})


def _shard_fov(sets: list[ShardSet], fallback: dict[str, Any]) -> dict[str, Any]:
    """The FoV config the shards were cut with, as their manifests record it (else ``fallback``)."""
    for s in sets:
        for node in (s.manifest.get("config", {}), s.manifest):
            if isinstance(node, dict) and isinstance(node.get("fov"), dict):
                return node["fov"]
    return fallback


def iter_depth_batches(sets: list[ShardSet], batch_size: int, view_yaws_deg: tuple[float, ...] = (0.0,),
                       fov: FovConfig | None = None, empty: EmptyShare | None = None,
                       view_jitter_deg: float = 0.0) -> Iterator[tuple[dict[str, list], np.ndarray]]:
    """Stream (metadata columns, depth_m (B * n, H, W) float32) batches over all drives' (keyframe, view)
    rows, n depth images per view (:func:`stages.index.view_jitter.render_offsets`)."""
    return iter_view_batches(sets, view_yaws_deg, fov or FovConfig(), batch_size, empty, render_offsets(view_jitter_deg))


def _view_empty(empty: EmptyShare, reuse) -> dict[str, dict[str, float]]:
    """The manifest's ``view_empty_fraction``: measured for encoded drives, the parent's for copied ones."""
    parent = getattr(reuse.parent, "view_empty_fraction", None) or {}
    out = {d: parent[d] for d in reuse.drives if d in parent}
    out.update(empty.fractions())
    return dict(sorted(out.items()))


def _version_manifest(version: str, sets: list[ShardSet], files, trained, reuse, parent: MapManifest | None,
                      parent_name: str | None, *,
                      map_name: str, model_name: str, model_checksum: str, model_cfg: dict[str, Any], dim: int, index_spec,
                      n_total: int, shard_fov: dict[str, Any], yaws: tuple[float, ...], jitter: float, view_empty: dict, shas: dict[str, str],
                      fp: str, keys: dict[str, str]) -> MapManifest:
    """The manifest of map version ``version``: its inputs (drives, model, shard sets), what was written
    (rows files, index), what was reused from ``parent`` and when each drive joined the map."""
    frames = files.frames
    created = datetime.now(timezone.utc).isoformat(timespec="seconds")
    drives = [s.drive for s in sets]
    return MapManifest(
        name=map_name, version=version, created_utc=created,
        model_name=model_name, model_checksum=model_checksum, model_config=model_cfg,
        preset=str(model_cfg.get("preset", "")), descriptor_dim=dim, index=spec_dict(index_spec),
        keyframe_count=n_total, drives=drives, world_frame=next(iter(frames)),
        fov=shard_fov, shard_sets={s.drive: s.manifest for s in sets},
        view_yaws_deg=list(yaws), view_jitter_deg=jitter, view_empty_fraction=view_empty,
        shard_set_sha256=shas, fingerprint=fp, georef=map_georef({s.drive: s.manifest for s in sets}),
        **files.manifest_fields(),
        parent_version=parent_name, drive_reuse_keys=keys,
        reused_drives=sorted(reuse.drives), drive_added=drive_added(parent, reuse.drives, drives, version, created),
        index_trained_by=trained.trained_by or version, index_trained_keyframes=trained.trained_keyframes,
    )


def _verify_kept(map_dir: Path, fp: str, reuse, rebuild: bool, keeps_index: bool) -> None:
    """sha256-check the versions a build would use as they are: the one with the same inputs (a no-op or a
    switch) and CURRENT when its rows or trained index are copied (InputError naming the file)."""
    kept = []
    same = None if rebuild else find_version(map_dir, fp)
    if same is not None:
        kept.append(map_dir / same)
    if reuse.parent is not None and (reuse.drives or keeps_index):
        kept.append(Path(reuse.parent_dir))
    for folder in dict.fromkeys(kept):
        try:
            verify_files(folder, read_manifest(folder))
        except InputError as exc:
            raise InputError(f"{exc}; `modalink build-map --rebuild` encodes every drive afresh") from None


def build_map(
    sets: list[ShardSet],
    encoder: DescriptorModel,
    map_dir: Path,
    *,
    map_name: str,
    model_name: str,
    index_kind: str = "flat",
    compact_dim: int = 256,
    batch_size: int = 16,
    fov: dict[str, Any] | None = None,
    on_progress: Callable[[int], None] | None = None,
    view_yaws_deg: tuple[float, ...] = (0.0,),
    view_jitter_deg: float = 0.0,
    view_empty_warn_excess: float = 0.3,
    rebuild: bool = False,
    retrain_index: bool = False,
    parent_version: Any = ANY_PARENT,
    verify_reused: bool = True,
) -> PublishResult:
    """Encode the depth images of every view of every keyframe of ``sets``; publish ``map_dir/vNNNN`` (or reuse one).

    Args:
        sets: the drives' shard sets (from :func:`open_shard_set`).
        encoder: the trained model; its checksum is part of the version's input fingerprint.
        map_dir: ``<workspace>/maps/<name>``.
        on_progress: called with the number of rows (keyframe views) encoded or copied in each batch.
        view_yaws_deg: the headings each keyframe is rendered at (``stages.index.view_render``).
        view_jitter_deg: each view's descriptor pooled over renders this far to either side
            (``stages.index.view_jitter``; 0 = the view's own image only).
        rebuild: encode every drive (no rows copied from CURRENT) and publish even for known inputs.
        retrain_index: train the compact index afresh instead of keeping CURRENT's PCA / IVF.
        parent_version: the version CURRENT named when the caller chose ``sets`` (default: read it now);
            the publish fails with "map NAME moved to vM while this build ran; run again" once it has moved.
        verify_reused: check the sha256 of every file of a version this build keeps (an up-to-date
            version) or copies rows or a trained index from (CURRENT) before using it.

    Returns:
        The version, whether it was created (False: same inputs as an existing version) and ``warnings``
        (views a drive's LiDAR cannot fill, see ``empty_view_warnings``).
    """
    sets = sorted(sets, key=lambda s: s.drive)
    if not sets:
        raise InputError("no drives to map; ingest drives with `modalink ingest` first")
    counts = {s.drive: shard_rows(s.parts) for s in sets}
    yaws = tuple(float(y) for y in view_yaws_deg)
    n_total = sum(counts.values()) * len(yaws)  # one row (faiss id) per keyframe view
    shard_fov = _shard_fov(sets, fov or {})
    empty = EmptyShare()
    dim = int(encoder.descriptor_dim)
    spec = plan_index(index_kind, n_total, dim, compact_dim)
    shas = {s.drive: s.sha256 for s in sets}
    jitter = float(view_jitter_deg)
    n_renders = len(render_offsets(jitter))
    views_request = {"view_yaws_deg": list(yaws), **({"view_jitter_deg": jitter} if jitter else {})}
    fp = fingerprint(encoder.checksum, shas, {**spec.request(), **views_request})
    model_cfg = _config_dict(getattr(encoder, "config", {}))
    # how rows are made beyond model and shards (a drive whose request is unchanged keeps its rows)
    # (batch size too: a batch's split changes the last bits of some descriptors)
    render = {"fov": fov or {}, "batch_size": batch_size, "precision": str(getattr(encoder, "precision", "fp32")),
              **views_request}
    parent, parent_name = base_or_damaged(Path(map_dir), parent_version, rebuild)
    keys = {s.drive: drive_reuse_key(encoder.checksum, s.sha256, render) for s in sets}
    reuse = plan_reuse(*parent, keys, enabled=not rebuild)
    if verify_reused:
        try:
            _verify_kept(Path(map_dir), fp, reuse, rebuild, spec.kind == "compact" and not retrain_index)
        except BaseException:
            reuse.close()
            raise

    def write(tmp: Path, version: str) -> None:
        # Bounded memory and cost of what changed: drives' rows files are linked from the parent or
        # written as encoded (stages.index.version_writer); a compact index keeps a uniform reservoir
        # sample for its PCA when it is trained afresh.
        trained = plan_trained_index(spec, n_total, encoder.checksum, reuse, retrain_index)
        reservoir = Reservoir(spec.pca_train_samples, dim) if spec.kind == "compact" and trained.index is None else None

        def encode(todo: list[ShardSet]):  # a batch never spans two drives: reused rows = rebuilt rows
            batches = iter_depth_batches(todo, batch_size, yaws, fov_config(shard_fov), empty, jitter)
            return pooled_descriptors(encode_batches(encoder, "depth", batches), n_renders)

        files = write_rows(tmp, sets, reuse, encode, dim, {d: c * len(yaws) for d, c in counts.items()}, reservoir, on_progress)
        frames = files.frames
        if len(frames) > 1:
            raise InputError(f"drives {', '.join(counts)} are in different world frames ({', '.join(sorted(frames))}); map them separately with --drives")
        index_spec = write_compact(files, spec, trained, reuse, reservoir.sample() if reservoir else None) if spec.kind == "compact" else spec
        manifest = _version_manifest(
            version, sets, files, trained, reuse, parent[1], parent_name if isinstance(parent_name, str) else None,
            map_name=map_name, model_name=model_name,
            model_checksum=encoder.checksum, model_cfg=model_cfg, dim=dim, index_spec=index_spec, n_total=n_total,
            shard_fov=shard_fov, yaws=yaws, jitter=jitter, view_empty=_view_empty(empty, reuse), shas=shas, fp=fp, keys=keys)
        (tmp / MANIFEST_NAME).write_text(json.dumps(manifest.to_dict(), indent=2, sort_keys=True) + "\n")

    try:
        result = publish_version(Path(map_dir), fp, write, parent=parent_name,
                                 force=rebuild or (retrain_index and spec.kind == "compact"))
    finally:
        reuse.close()
    manifest = json.loads((Path(map_dir) / result.version / MANIFEST_NAME).read_text())
    result.warnings = empty_view_warnings(manifest.get("view_empty_fraction", {}), view_empty_warn_excess)
    return result
