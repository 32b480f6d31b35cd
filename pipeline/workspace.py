"""The workspace: one folder holding every stage's outputs at fixed templates.

    <workspace>/shards/<drive_id>/part-NNNNN.parquet + manifest.json
    <workspace>/models/<name>/model.pt + manifest.json
    <workspace>/maps/<name>/vNNNN/ (manifest.json, rows-<drive>.parquet, compact: index.faiss + codes-<drive>.parquet) + CURRENT
    <workspace>/runs/                                    run manifests

Chosen by ``--workspace DIR``, else ``$MODALINK_WORKSPACE``, else ``./modalink-workspace``.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from schemas.errors import ConfigError, WorkspaceError

ENV_VAR = "MODALINK_WORKSPACE"
DEFAULT_DIR = "modalink-workspace"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def check_name(name: str, what: str) -> str:
    """Validate a drive id / model / map name: letters, digits, '.', '_', '-' (no paths)."""
    if not _NAME_RE.match(name or "") or name in (".", ".."):
        raise ConfigError(f"invalid {what} name {name!r}: use letters, digits, '.', '_' and '-' only (max 128)")
    return name


@dataclass(frozen=True)
class Workspace:
    """Paths of one workspace. Creating the object touches nothing on disk."""

    root: Path

    @classmethod
    def resolve(cls, given: str | os.PathLike | None) -> "Workspace":
        """The workspace from the CLI option, the environment, or the default."""
        root = given or os.environ.get(ENV_VAR) or DEFAULT_DIR
        return cls(Path(root).expanduser().resolve())

    @property
    def shards_dir(self) -> Path:
        return self.root / "shards"

    def shard_dir(self, drive_id: str) -> Path:
        """Folder of one drive's shards."""
        return self.shards_dir / check_name(drive_id, "drive")

    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    def model_dir(self, name: str) -> Path:
        return self.models_dir / check_name(name, "model")

    @property
    def maps_dir(self) -> Path:
        return self.root / "maps"

    def map_dir(self, name: str) -> Path:
        return self.maps_dir / check_name(name, "map")

    @property
    def runs_dir(self) -> Path:
        return self.root / "runs"

    def drive_ids(self) -> list[str]:
        """Drives that have a complete shard set (a manifest.json written last by ingest)."""
        if not self.shards_dir.is_dir():
            return []
        return sorted(p.name for p in self.shards_dir.iterdir() if (p / "manifest.json").is_file())

    def require_drives(self, wanted: list[str] | tuple[str, ...] | None) -> list[str]:
        """The requested drives (default: all), each checked to exist."""
        have = self.drive_ids()
        if not wanted:
            if not have:
                raise WorkspaceError(f"no ingested drives in {self.shards_dir}; run `modalink ingest LOG` first")
            return have
        missing = [d for d in wanted if d not in have]
        if missing:
            raise WorkspaceError(
                f"drive(s) {', '.join(missing)} not in {self.shards_dir} (have: {', '.join(have) or 'none'}); "
                f"ingest them first"
            )
        return list(wanted)

    def model_names(self) -> list[str]:
        """Models with a complete checkpoint, newest first (by mtime)."""
        if not self.models_dir.is_dir():
            return []
        done = [p for p in self.models_dir.iterdir() if (p / "model.pt").is_file()]
        return [p.name for p in sorted(done, key=lambda p: (p / "model.pt").stat().st_mtime, reverse=True)]

    def map_names(self) -> list[str]:
        """Maps with a CURRENT (the versions it may name are checked where they are read)."""
        if not self.maps_dir.is_dir():
            return []
        # any CURRENT entry: a damaged one (a folder, a looping link) is then named, not left out
        return sorted(p.name for p in self.maps_dir.iterdir() if os.path.lexists(p / "CURRENT"))


def foreign_map_note(folder: Path, manifest_name: str) -> str | None:
    """The warning for a map version whose manifest names another map than the folder it lives in (a
    version folder copied from another map, or a map folder renamed by hand): its rows are that map's, and
    the poses and reports name that map. None when the names agree."""
    here = Path(folder).parent.name
    if manifest_name == here:
        return None
    return (f"map {here} {Path(folder).name} was built as map {manifest_name!r} (a copied or renamed map folder); "
            f"its rows are map {manifest_name}'s, and outputs name it so; rebuild it with "
            f"`modalink build-map --name {here} --drives ... --rebuild` to make it map {here}'s own")
