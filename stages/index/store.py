"""Versioned map store: immutable ``vNNNN`` folders and an atomically switched ``CURRENT``.

Writing a version: everything goes into a temp folder ``.tmp-vNNNN.<pid>.<random>`` inside the map
folder (each file fsynced, manifest last), the folder is fsynced and renamed to ``vNNNN`` (atomic on
POSIX), then ``CURRENT`` is replaced atomically (``CURRENT.tmp`` written, fsynced, renamed). A writer
killed at any point leaves either nothing visible or a complete version; the next run removes dead
writers' temp folders and, when a complete version with the same input fingerprint exists, only
switches ``CURRENT`` to it. Publishing is a compare-and-swap under the map's publish lock
(:mod:`stages.index.locks`): a build records the version CURRENT named when it read its inputs and
publishes only if CURRENT still names it, so concurrent builds never drop each other's drives. Readers resolve ``CURRENT`` once and then read an immutable folder, so a
concurrent build never shows them a half version.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
import stat
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from schemas.errors import ConfigError, InputError, WorkspaceError
from schemas.map import (
    CURRENT_NAME, MANIFEST_NAME, VERSION_RE, MapManifest, version_name, version_number,
)
from schemas.versioning import SEAL_KEY, seal
from stages.index.locks import publish_lock
from stages.io.atomic import as_created, fsync_dir, naming_os_errors, remove_stale_temps, temp_prefix, write_bytes_atomic


_MAP_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")  # as the workspace's names


def fingerprint(model_checksum: str, shard_set_sha256: dict[str, str], index_request: dict[str, Any]) -> str:
    """sha256 over everything a map version depends on (model, each drive's shard-set manifest, index)."""
    doc = {"model": model_checksum, "shards": dict(sorted(shard_set_sha256.items())), "index": index_request}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def list_versions(map_dir: Path) -> list[str]:
    """Complete versions (folder ``vNNNN`` holding a manifest), oldest first."""
    map_dir = Path(map_dir)
    if not map_dir.is_dir():
        return []
    out = [p.name for p in map_dir.iterdir() if VERSION_RE.match(p.name) and (p / MANIFEST_NAME).is_file()]
    return sorted(out, key=lambda n: version_number(n, str(map_dir)))


def current_version(map_dir: Path) -> str | None:
    """The version ``CURRENT`` names (validated: a bare ``vNNNN`` that exists), or None.

    Raises:
        InputError: CURRENT is not text, not a version name, or names no complete version; the line says how
            ``build-map --rebuild`` replaces it.
    """
    path = Path(map_dir) / CURRENT_NAME

    def refuse(why: str) -> InputError:  # the repair line reads the versions' manifests: only when refusing
        return InputError(f"{path}: {why}; rebuild the map: `modalink build-map --name {Path(map_dir).name} "
                          f"--drives {_drives_of(map_dir)} --rebuild`")

    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        if exc.errno not in (errno.EISDIR, errno.ELOOP):
            raise
        what = "a folder" if exc.errno == errno.EISDIR else "a symbolic link that points back at itself"
        raise refuse(f"{what}, not a file naming the version") from None
    try:
        name = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise refuse(f"not a version name ({len(raw)} bytes that are not text)") from None
    if not VERSION_RE.match(name):
        raise refuse(f"{name[:40]!r} is not a map version (expected vNNNN, e.g. v0001)")
    if not (Path(map_dir) / name / MANIFEST_NAME).is_file():
        raise refuse(f"names {name}, which is not a complete version")
    return name


def _drives_of(map_dir: Path) -> str:
    """The drives of the newest version whose manifest reads (for a repair line), else 'DRIVES'."""
    for ver in reversed(list_versions(map_dir)):
        with contextlib.suppress(InputError, OSError):
            return ",".join(read_manifest(Path(map_dir) / ver).drives) or "DRIVES"
    return "DRIVES"


class _Any:  # a sentinel
    def __repr__(self):
        return "ANY"


ANY_PARENT = _Any()  # publish without a compare-and-swap of CURRENT (the caller did not read it)


class _Damaged:  # a sentinel
    def __repr__(self):
        return "DAMAGED"


DAMAGED_CURRENT = _Damaged()  # the parent of a --rebuild whose CURRENT is unreadable: it names no version


def base_version(map_dir: Path, expect: Any = ANY_PARENT) -> tuple[Path | None, MapManifest | None]:
    """(folder, manifest) of the version CURRENT names now, the base a new version derives from; (None, None) if none.

    ``expect`` (a version or None, unless ``ANY_PARENT``): what the caller read CURRENT as before; if it has moved since, raise.
    """
    ver = _check_parent(map_dir, expect)
    if ver is None:
        return None, None
    return Path(map_dir) / ver, read_manifest(Path(map_dir) / ver)


def base_or_damaged(map_dir: Path, expect: Any = ANY_PARENT, rebuild: bool = False) -> tuple[tuple[Path | None, MapManifest | None], Any]:
    """(CURRENT's folder and manifest, its version name). With ``rebuild``, a CURRENT whose manifest is refused
    (edited, corrupt) is still the parent by name: a full rebuild takes nothing from it, and this is how a
    damaged map is repaired. A CURRENT that names no version at all (garbage, a lost version) is the parent
    :data:`DAMAGED_CURRENT`: the rebuild replaces it if it is still that damaged file when it publishes."""
    if expect is DAMAGED_CURRENT:
        _check_parent(map_dir, expect)  # raises if CURRENT was repaired meanwhile
        return (None, None), DAMAGED_CURRENT
    try:
        folder, manifest = base_version(map_dir, expect)
    except InputError:
        if not rebuild:
            raise
        try:
            name = current_version(map_dir)
        except InputError:
            return (None, None), DAMAGED_CURRENT
        return (None, None), name
    return (folder, manifest), (manifest.version if manifest else None)


def set_current(map_dir: Path, version: str) -> None:
    """Atomically point ``CURRENT`` at ``version`` (CURRENT.tmp, fsync, rename)."""
    version_number(version, str(map_dir))
    write_bytes_atomic(Path(map_dir) / CURRENT_NAME, (version + "\n").encode())


def parse_ref(ref: str) -> tuple[str, str | None]:
    """``'name@v0002' -> ('name', 'v0002')``; ``'name' -> ('name', None)``."""
    name, _, ver = ref.partition("@")
    if ver:
        version_number(ver, f"map reference {ref!r}")
    return name, (ver or None)


def read_manifest(version_dir: Path) -> MapManifest:
    """Read and validate ``vNNNN/manifest.json``."""
    path = Path(version_dir) / MANIFEST_NAME
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise InputError(f"{path}: missing; the map version is incomplete, run `modalink build-map` again") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:  # text that is not JSON, bytes that are not text
        raise InputError(f"{path}: not valid JSON ({exc}); the map is corrupt, rebuild it") from None
    manifest = MapManifest.from_dict(data, str(path))
    if manifest.version != Path(version_dir).name:
        raise InputError(f"{path}: says version {manifest.version} but lives in {Path(version_dir).name}; the map is corrupt, rebuild it")
    return manifest


def resolve(maps_dir: Path, ref: str | None) -> tuple[Path, MapManifest]:
    """The version folder and manifest of ``name[@vNNNN]`` (default: the only map; version: CURRENT).

    Raises:
        WorkspaceError: no map, several maps and no name, unknown name or version.
    """
    maps_dir = Path(maps_dir)
    names = sorted(p.name for p in maps_dir.iterdir() if os.path.lexists(p / CURRENT_NAME)) if maps_dir.is_dir() else []
    if ref is None:
        if not names:
            raise WorkspaceError(f"no map in {maps_dir}; build one with `modalink build-map`")
        if len(names) > 1 and "default" not in names:
            raise WorkspaceError(f"several maps in {maps_dir} ({', '.join(names)}); choose one with --map NAME")
        ref = names[0] if len(names) == 1 else "default"
    name, ver = parse_ref(ref)
    if not _MAP_NAME_RE.match(name) or name in (".", ".."):
        raise ConfigError(f"--map {ref!r}: {name!r} is not a map name (letters, digits, '.', '_', '-'; no paths); "
                          f"see `modalink maps list`")
    map_dir = maps_dir / name
    if not map_dir.is_dir():
        raise WorkspaceError(f"no map named {name!r} in {maps_dir} (have: {', '.join(names) or 'none'}); see `modalink maps list`")
    if ver is None:
        ver = current_version(map_dir)
        if ver is None:
            raise WorkspaceError(f"map {name!r} has no complete version yet; run `modalink build-map --name {name}`")
    elif ver not in list_versions(map_dir):
        have = ", ".join(list_versions(map_dir)) or "none"
        raise WorkspaceError(f"map {name!r} has no version {ver} (have: {have}); see `modalink maps show {name}`")
    return map_dir / ver, read_manifest(map_dir / ver)


def remove_dead_temps(map_dir: Path) -> int:
    """Delete temp folders/files of writers that are no longer running (killed builds); return how many."""
    return remove_stale_temps(map_dir)


def find_version(map_dir: Path, fp: str) -> str | None:
    """The newest complete version whose manifest has input fingerprint ``fp``."""
    for ver in reversed(list_versions(map_dir)):
        with contextlib.suppress(InputError):
            if read_manifest(Path(map_dir) / ver).fingerprint == fp:
                return ver
    return None


def fsync_tree(folder: Path) -> None:
    """fsync every file in ``folder`` and the folder itself.

    A file with several links is a published version's file linked into this one: its data was made
    durable when that version was published, and the folder's fsync makes the new name durable, so it is
    not fsynced again (hundreds of reused drives would cost seconds on a busy disk)."""
    for p in Path(folder).iterdir():
        st = p.lstat()
        if stat.S_ISREG(st.st_mode) and st.st_nlink == 1:
            with open(p, "rb") as fh:
                os.fsync(fh.fileno())
    fsync_dir(Path(folder))


@dataclass
class PublishResult:
    """What :func:`publish_version` did: ``created`` False means an existing version was reused."""

    version: str
    created: bool
    switched: bool  # CURRENT changed
    warnings: list[str] = field(default_factory=list)  # for the user (e.g. views a LiDAR cannot fill)


def publish_version(map_dir: Path, fp: str, write: Callable[[Path, str], None], *, parent: Any = ANY_PARENT,
                    force: bool = False) -> PublishResult:
    """Create the next version with ``write(temp_dir, version_name)`` unless inputs ``fp`` are already mapped.

    ``write`` fills the temp folder (manifest.json last). Same fingerprint as CURRENT: no-op. Same as an
    older complete version (e.g. a build killed after its rename): CURRENT is switched to it.

    Args:
        parent: the version CURRENT named when the caller read its inputs (None: no CURRENT yet). Under
            the map's publish lock, CURRENT must still name it, else :class:`WorkspaceError` "map NAME
            moved to vM while this build ran; run again" and nothing is published.
        force: publish a new version even when one with the same fingerprint exists (a full rebuild).
    """
    map_dir = Path(map_dir)
    map_dir.mkdir(parents=True, exist_ok=True)
    remove_dead_temps(map_dir)
    if not force:
        with publish_lock(map_dir):
            done = _reuse_existing(map_dir, fp, parent)
        if done is not None:
            return done
    have = [version_number(v, str(map_dir)) for v in list_versions(map_dir)]
    planned = version_name((max(have) if have else 0) + 1)
    tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(planned), dir=map_dir))
    as_created(tmp, folder=True)
    with naming_os_errors(map_dir / planned):  # a writer's OSError without a path: the version being written
        try:
            write(tmp, planned)
            if not (tmp / MANIFEST_NAME).is_file():
                raise InputError(f"{map_dir}: the map writer produced no {MANIFEST_NAME}; nothing was published")
            fsync_tree(tmp)
            with publish_lock(map_dir):
                done = None if force else _reuse_existing(map_dir, fp, parent)
                if done is not None:
                    shutil.rmtree(tmp, ignore_errors=True)
                    return done
                _check_parent(map_dir, parent)
                have = [version_number(v, str(map_dir)) for v in list_versions(map_dir)]
                ver = version_name((max(have) if have else 0) + 1)
                if ver != planned:  # a killed build left a complete version under our number
                    _restamp_manifest(tmp, planned, ver)
                os.rename(tmp, map_dir / ver)
                fsync_dir(map_dir)
                set_current(map_dir, ver)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return PublishResult(ver, created=True, switched=True)


def _check_parent(map_dir: Path, parent: Any) -> str | None:
    """CURRENT (under the publish lock); raises when it no longer names ``parent``."""
    if parent is DAMAGED_CURRENT:
        try:
            current = current_version(map_dir)
        except InputError:
            return None  # still the damaged CURRENT this rebuild replaces
        raise WorkspaceError(f"map {Path(map_dir).name} moved to {current} while this build ran; run again")
    current = current_version(map_dir) if (Path(map_dir) / CURRENT_NAME).exists() else None
    if parent is not ANY_PARENT and current != parent:
        raise WorkspaceError(f"map {Path(map_dir).name} moved to {current} while this build ran; run again")
    return current


def _reuse_existing(map_dir: Path, fp: str, parent: Any) -> PublishResult | None:
    """Same inputs as CURRENT: no-op; as an older version: switch to it (if CURRENT is still ``parent``)."""
    current = current_version(map_dir) if (Path(map_dir) / CURRENT_NAME).exists() else None
    existing = find_version(map_dir, fp)
    if existing is None:
        return None
    if existing == current:
        return PublishResult(existing, created=False, switched=False)
    _check_parent(map_dir, parent)
    set_current(map_dir, existing)
    return PublishResult(existing, created=False, switched=True)


def _restamp_manifest(tmp: Path, old: str, new: str) -> None:
    """Rename a not yet published version: every manifest value naming ``old`` now names ``new``."""
    def swap(node):
        if isinstance(node, dict):
            return {k: swap(v) for k, v in node.items()}
        if isinstance(node, list):
            return [swap(v) for v in node]
        return new if node == old else node

    path = Path(tmp) / MANIFEST_NAME
    data = swap(json.loads(path.read_text()))
    if SEAL_KEY in data:
        data = seal(data)
    write_bytes_atomic(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())
