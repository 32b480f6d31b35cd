"""Output paths checked before a command does its work: none may replace one of its inputs, two outputs may
not be one file, and none may land in the folders modalink keeps in the workspace (shard sets, map
versions, models), whose files are sealed by their manifests."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

from pipeline.workspace import Workspace
from schemas.errors import ConfigError


def _same(a: Path, b: Path) -> bool:
    """One file (or folder): the same resolved path, or the same inode (a hard link, another spelling)."""
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # either is missing (or unreadable): not the same existing file
        return False


def _inside(path: Path, folder: Path) -> bool:
    return path.resolve().is_relative_to(folder.resolve())


def check_outputs(outputs: Sequence[tuple[str, Path | None]], inputs: Sequence[tuple[str, Path]] = (),
                  workspace: Workspace | None = None, sealed: Sequence[Path] = (), folders: bool = False) -> None:
    """Raise ConfigError (one line: which flag, which path, what to do) for an output that would replace an
    input, repeat another output, or write into the workspace's shards/, maps/ or models/ folders.

    Args:
        outputs: (flag, path) of each output the command writes; None = not written.
        inputs: (what, path) of each file or folder the command reads (e.g. ("the log", drive.mcap)).
        workspace: the workspace the command uses, if any.
        sealed: more folders modalink keeps (e.g. a map given by its path, outside the workspace).
        folders: the outputs are folders (evaluate's), not files.
    """
    seen: list[tuple[str, Path]] = []
    for flag, out in outputs:
        if out is None:
            continue
        if not str(out).strip():  # click makes '' the path '.'; the shell's empty variable, never meant
            raise ConfigError(f"{flag} '': give a {'folder' if folders else 'file'} path")
        out = Path(out)
        if not folders and (out.name in ("", ".", "..") or out.is_dir()):
            raise ConfigError(f"{flag} {out}: a folder; give a file path")
        for what, given in inputs:
            if _same(out, Path(given)):
                raise ConfigError(f"{flag} {out} is {what} this command reads; writing it would replace it: give "
                                  "another path")
        for other_flag, other in seen:
            if _same(out, other):
                raise ConfigError(f"{other_flag} and {flag} are the same file {out}; give each its own path")
        kept = [] if workspace is None else [workspace.shards_dir, workspace.maps_dir, workspace.models_dir]
        for folder in kept + [Path(f) for f in sealed]:
            if _inside(out, folder):
                raise ConfigError(f"{flag} {out} lies inside {folder}, whose files modalink writes and seals "
                                  "itself; give a path outside it")
        seen.append((flag, out))


def probe_writable(path: Path) -> None:
    """Create and remove a temp file beside ``path`` (its folder made if missing), so a read-only or full place
    is the OS's one line before any work, not after it (the temp file carries the writer's prefix)."""
    import tempfile

    from stages.io.atomic import make_folder, temp_prefix

    parent = Path(path).parent
    make_folder(parent)
    fd, name = tempfile.mkstemp(prefix=temp_prefix(Path(path).name), dir=parent)
    os.close(fd)
    os.unlink(name)
