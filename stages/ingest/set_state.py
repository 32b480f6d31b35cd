"""Is the shard set on disk what this ingest would write, and what did an interrupted run leave?

A set's manifest records its inputs key (:func:`inputs_key`); a rerun with the same key and a verified set
is a no-op, any difference is named (:func:`stale_reason`) and the set is rebuilt. While a set is being
written, ``.progress.json`` lists its finished parts, so an interrupted run resumes after them
(:func:`resumable_parts`).
"""
from __future__ import annotations

import json
from pathlib import Path

from schemas.config import ModalinkConfig
from schemas.errors import InputError
from schemas.shard import SHARD_CONTRACT
from stages.ingest.code_version import SHARD_CODE_VERSION
from stages.io.atomic import remove_stale_temps, sha256_file
from stages.shards.verify import verify_shard_set
from stages.shards.writer import part_name

MANIFEST = "manifest.json"
PROGRESS = ".progress.json"


def inputs_key(fingerprint: dict, cfg: ModalinkConfig, drive_id: str) -> dict:
    """What a shard set is made from, as recorded in its manifest: only what changes the shard bytes (the
    log, the drive id, the config sections ingest uses, the shard contract and the shard code version)."""
    c = cfg.to_dict()
    return {"drive_id": drive_id, "input": fingerprint,
            "config": {k: c[k] for k in ("source", "keyframes", "fov")},
            "shard_contract": str(SHARD_CONTRACT), "code_version": SHARD_CODE_VERSION}


def stale_reason(old: dict, key: dict) -> str:
    """Why a set made with inputs key ``old`` is not what ``key`` would make (first difference)."""
    if "shard_contract" in old and old["shard_contract"] != key["shard_contract"]:
        return f"it has shard contract {old['shard_contract']}, this version writes {key['shard_contract']}"
    if old.get("code_version", 1) != key["code_version"]:
        return f"it was made by shard code version {old.get('code_version', 1)}, this version is {key['code_version']}"
    if old.get("input") != key["input"]:
        return "the log differs from the one it was made from"
    changed = [k for k in key["config"] if (old.get("config") or {}).get(k) != key["config"][k]]
    if changed:
        return f"the config changed ({', '.join(changed)})"
    return "its drive id or inputs differ"


def set_state(shard_dir: Path, key: dict, verify: bool) -> tuple[str | None, dict]:
    """(None, manifest) when ``shard_dir`` holds a complete, verified set of ``key``; else (why not, {}).

    The reason is "" when there is no set at all (a first ingest)."""
    if not (shard_dir / MANIFEST).is_file():
        return "", {}
    try:
        manifest = json.loads((shard_dir / MANIFEST).read_text())
        old = manifest.get("inputs_key") if isinstance(manifest, dict) else None
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as exc:
        return f"its manifest is unreadable ({exc})", {}
    if old != key:
        return stale_reason(old if isinstance(old, dict) else {}, key), {}
    if verify:
        try:
            verify_shard_set(shard_dir, key["drive_id"], check_sha256=True)
        except InputError as exc:
            return str(exc).split(" (")[0].removeprefix(f"drive {key['drive_id']}: "), {}
    return None, manifest


def recorded_parts(progress: Path, key: dict, rows_per_part: int) -> list[dict]:
    """The finished parts ``.progress.json`` records for these inputs; [] when it is absent, for other inputs
    or not what an ingest writes (damaged, edited): the set is then written from its first part again."""
    try:
        saved = json.loads(progress.read_bytes())
    except (OSError, ValueError):  # absent or unreadable; not JSON, or bytes that are not text
        return []
    if not isinstance(saved, dict) or saved.get("inputs_key") != key or saved.get("rows_per_part") != rows_per_part:
        return []
    parts = saved.get("parts")
    if not isinstance(parts, list) or not all(_part_entry(p) for p in parts):
        return []
    ends = [p["plan_end"] for p in parts]
    if ends != sorted(set(ends)) or any(b - a < rows_per_part for a, b in zip([0] + ends, ends)):
        return []  # each part ends later, after at least rows_per_part plan positions
    return parts


def _part_entry(entry) -> bool:
    """One ``parts`` entry as `_Parts.add` records it: plan_end and empty_clouds counts, the part's sha256."""
    return (isinstance(entry, dict) and isinstance(entry.get("sha256"), str)
            and all(type(entry.get(k)) is int and entry[k] >= 0 for k in ("plan_end", "empty_clouds")))


def resumable_parts(shard_dir: Path, key: dict, rows_per_part: int) -> list[dict]:
    """The finished parts an interrupted run with these inputs left (from .progress.json); clears the rest."""
    remove_stale_temps(shard_dir)
    if not shard_dir.is_dir():
        return []
    done = recorded_parts(shard_dir / PROGRESS, key, rows_per_part)
    # Keep the longest prefix of recorded parts that are all still on disk with the bytes recorded: a part
    # damaged after the interruption is written again, never sealed into the new set's manifest.
    n = 0
    while n < len(done) and (shard_dir / part_name(n)).is_file() and sha256_file(shard_dir / part_name(n)) == done[n]["sha256"]:
        n += 1
    done = done[:n]
    (shard_dir / MANIFEST).unlink(missing_ok=True)  # the set is being rewritten: not complete any more
    for p in shard_dir.glob("part-*.parquet"):
        if int(p.stem.split("-")[1]) >= n:
            p.unlink()
    return done
