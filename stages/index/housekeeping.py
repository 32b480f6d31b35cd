"""Map housekeeping: what changed between two versions, the drives of one, and pruning old versions."""
from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from schemas.errors import InputError
from schemas.map import MANIFEST_NAME, MapManifest
from stages.index.locks import publish_lock, try_exclusive
from stages.index.store import current_version, list_versions, read_manifest
from stages.io.atomic import fsync_dir, temp_prefix


@dataclass
class DriveRows:
    """One drive of a map version: its rows, keyframes, recording span and when it was encoded."""

    drive: str
    rows: int
    keyframes: int
    first_stamp_ns: int
    last_stamp_ns: int
    added_version: str = ""
    added_utc: str = ""


def drive_rows(version_dir: Path, manifest: MapManifest) -> list[DriveRows]:
    """Per-drive counts and stamp ranges read from the version's descriptors (drive, keyframe, stamp)."""
    from stages.index.layout import read_rows

    t = read_rows(Path(version_dir), manifest, ["drive", "keyframe_index", "stamp_ns"]).to_pydict()
    drive = np.asarray(t["drive"], dtype=object)
    kf = np.asarray(t["keyframe_index"], np.int64)
    stamp = np.asarray(t["stamp_ns"], np.int64)
    out = []
    for d in manifest.drives:
        sel = drive == d
        added = (manifest.drive_added or {}).get(d, {})
        out.append(DriveRows(d, int(sel.sum()), len(np.unique(kf[sel])),
                             int(stamp[sel].min()) if sel.any() else 0, int(stamp[sel].max()) if sel.any() else 0,
                             added.get("version", ""), added.get("utc", "")))
    return out


def stamp_utc(stamp_ns: int) -> str:
    """``stamp_ns`` as an ISO UTC time to the second."""
    return datetime.fromtimestamp(stamp_ns / 1e9, tz=timezone.utc).isoformat(timespec="seconds")


@dataclass
class MapDiff:
    """What changed from version ``a`` to version ``b`` of a map."""

    a: str
    b: str
    drives_added: list[str] = field(default_factory=list)
    drives_removed: list[str] = field(default_factory=list)
    drives_changed: list[str] = field(default_factory=list)  # shard set or encoding changed: rows re-encoded
    keyframes_added: int = 0  # rows of added drives + growth of changed ones
    keyframes_removed: int = 0
    rows_a: int = 0
    rows_b: int = 0
    model: dict[str, Any] = field(default_factory=dict)  # {"a":, "b":, "same":}
    index: dict[str, Any] = field(default_factory=dict)


def diff_versions(dir_a: Path, a: MapManifest, dir_b: Path, b: MapManifest) -> MapDiff:
    """Drives and keyframe rows added / removed / re-encoded, model and index from ``a`` to ``b``."""
    rows_a = {r.drive: r.rows for r in drive_rows(dir_a, a)}
    rows_b = {r.drive: r.rows for r in drive_rows(dir_b, b)}
    out = MapDiff(a.version, b.version, rows_a=a.keyframe_count, rows_b=b.keyframe_count)
    out.drives_added = sorted(set(b.drives) - set(a.drives))
    out.drives_removed = sorted(set(a.drives) - set(b.drives))
    both = sorted(set(a.drives) & set(b.drives))
    key_a, key_b = a.drive_reuse_keys or {}, b.drive_reuse_keys or {}
    out.drives_changed = [d for d in both if a.shard_set_sha256.get(d) != b.shard_set_sha256.get(d)
                          or a.model_checksum != b.model_checksum or key_a.get(d, "?") != key_b.get(d, "?")]
    out.keyframes_added = sum(rows_b[d] for d in out.drives_added) + sum(max(0, rows_b[d] - rows_a[d]) for d in both)
    out.keyframes_removed = sum(rows_a[d] for d in out.drives_removed) + sum(max(0, rows_a[d] - rows_b[d]) for d in both)
    out.model = {"a": f"{a.model_name} ({a.model_checksum[:12]})", "b": f"{b.model_name} ({b.model_checksum[:12]})",
                 "same": a.model_checksum == b.model_checksum}
    fa, fb = a.index.get("factory", a.index.get("kind")), b.index.get("factory", b.index.get("kind"))
    def trained_by(m: MapManifest) -> str:  # a flat index has nothing trained
        return (m.index_trained_by or m.version) if m.index.get("kind") == "compact" else ""

    out.index = {"a": fa, "b": fb, "trained_by_a": trained_by(a), "trained_by_b": trained_by(b),
                 "retrained": bool(trained_by(b)) and trained_by(b) != trained_by(a)}
    return out


@dataclass
class PruneResult:
    """Versions removed by :func:`prune_versions`, and those kept although past ``keep``."""

    removed: list[str] = field(default_factory=list)
    kept_current: str | None = None
    kept_in_use: list[str] = field(default_factory=list)  # a reader (localize, a build's parent) holds them
    damaged: list[str] = field(default_factory=list)  # among ``removed``: their manifest.json did not read


def prune_versions(map_dir: Path, keep: int, dry_run: bool = False) -> PruneResult:
    """Remove all but the ``keep`` newest versions; never CURRENT's version nor one a reader has open.

    Runs under the publish lock (no version appears or becomes CURRENT meanwhile). A version is taken
    out of sight by a rename into a temp name first, so an interrupted prune leaves no half version.
    """
    if keep < 1:
        raise InputError(f"--keep {keep}: keep at least 1 version (CURRENT's is always kept)")
    map_dir = Path(map_dir)
    out = PruneResult()
    with publish_lock(map_dir):
        current = current_version(map_dir)
        out.kept_current = current
        versions = list_versions(map_dir)
        for ver in versions[: max(0, len(versions) - keep)]:
            if ver == current:
                continue
            fd = try_exclusive(map_dir / ver)
            if fd is None:
                out.kept_in_use.append(ver)
                continue
            try:
                try:
                    read_manifest(map_dir / ver)
                except InputError:
                    if not (map_dir / ver / MANIFEST_NAME).is_file():
                        raise  # a folder without a map manifest is not ours: left alone
                    out.damaged.append(ver)  # ours, damaged (what `build-map --rebuild` replaced): removed too
                if not dry_run:
                    gone = map_dir / (temp_prefix(f"pruned-{ver}") + "x")
                    os.rename(map_dir / ver, gone)
                    fsync_dir(map_dir)
                    shutil.rmtree(gone, ignore_errors=True)
                out.removed.append(ver)
            finally:
                os.close(fd)
    return out
