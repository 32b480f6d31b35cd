"""The build-map stage as one call: config and paths in, a result naming the version it published.

``build_map_version(cfg, BuildMapPaths(...))`` verifies the drives' shard sets, encodes every view of
every keyframe (``cfg.map.view_yaws_deg``) with the model, and publishes the next version of the map:
rows of drives unchanged since CURRENT are linked, not encoded again (stages/index/build.py), and the
same inputs twice publish nothing new. Reports through a callback; never prints.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from schemas.config import ModalinkConfig


@dataclass(frozen=True)
class BuildMapPaths:
    """What the stage reads and writes."""

    shard_sets: tuple[tuple[str, Path], ...]  # (drive id, its shard folder), in map order
    model: Path  # the encoder's model.pt
    map_dir: Path  # <workspace>/maps/<name>: versions vNNNN and CURRENT are written here


@dataclass
class BuildMapResult:
    """What ``build_map_version`` published (``created`` False: an existing version has these inputs)."""

    version: str
    version_dir: Path
    created: bool
    switched: bool  # CURRENT now names ``version`` and did not before
    keyframes: int  # keyframes of the drives (rows = keyframes x views)
    views: tuple[float, ...]
    warnings: list[str] = field(default_factory=list)  # shard sets and views (e.g. a view the LiDAR cannot fill)


def build_map_version(cfg: ModalinkConfig, paths: BuildMapPaths, encoder: Any | None = None,
                      model_name: str | None = None, verify_sha256: bool = True, rebuild: bool = False,
                      retrain_index: bool = False, on_progress: Callable[[int], None] | None = None) -> BuildMapResult:
    """Publish the next version of ``paths.map_dir`` from ``paths.shard_sets`` (``cfg.map``: index kind,
    compact dimension, batch size, view yaws).

    Args:
        encoder: anything with the encoder API; default: ``paths.model`` loaded in this process.
        model_name: the name the manifest records (default: the model file's folder name).
        rebuild: encode every drive again; retrain_index: train the compact index afresh.
        on_progress: called with the rows (keyframe views) encoded or linked in each batch.
    """
    from stages.encoder.api import load_encoder, model_name_of
    from stages.index.build import build_map, open_shard_set, shard_rows

    sets = [open_shard_set(d, Path(f), verify_sha256=verify_sha256) for d, f in paths.shard_sets]
    encoder = encoder if encoder is not None else load_encoder(Path(paths.model))
    name = Path(paths.map_dir).name
    model = model_name or model_name_of(paths.model)
    res = build_map(sets, encoder, Path(paths.map_dir), map_name=name, model_name=model, index_kind=cfg.map.index,
                    compact_dim=cfg.map.compact_dim, batch_size=cfg.map.batch_size, fov=asdict(cfg.fov),
                    on_progress=on_progress, view_yaws_deg=cfg.map.view_yaws_deg, view_jitter_deg=cfg.map.view_jitter_deg,
                    view_empty_warn_excess=cfg.map.view_empty_warn_excess, rebuild=rebuild, retrain_index=retrain_index)
    return BuildMapResult(res.version, Path(paths.map_dir) / res.version, res.created, res.switched,
                          sum(shard_rows(s.parts) for s in sets), tuple(cfg.map.view_yaws_deg),
                          [w for s in sets for w in s.warnings] + list(res.warnings))
