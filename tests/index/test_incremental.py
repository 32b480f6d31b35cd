"""Incremental map versions: copied rows are the bytes a rebuild makes, add / remove / re-encode, the
compact index kept within 2x growth, compare-and-swap publishing, prune with reader leases, diff / show."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from schemas.errors import ConfigError, InputError, WorkspaceError
from stages.index.build import build_map, open_shard_set
from stages.index.housekeeping import prune_versions
from stages.index.layout import read_rows
from stages.index.loaded import open_map
from stages.index.store import current_version, list_versions, read_manifest
from tests.index.map_fixtures import place_depth, workspace_of_drives, write_drive

REPO = Path(__file__).resolve().parents[2]
DRIVES = {"a": list(range(10)), "b": list(range(20, 26)), "c": list(range(40, 48))}


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return workspace_of_drives(tmp_path_factory.mktemp("inc"), DRIVES, model_seeds=(0, 1))


def _cli(root: Path, *args: str, capsys=None):
    from pipeline.cli import main

    if capsys is not None:
        capsys.readouterr()
    code = main(["build-map", "--workspace", str(root), *args] if args and not args[0].startswith("maps") else list(args))
    out, err = capsys.readouterr() if capsys is not None else ("", "")
    return code, out, err


def _rows(version_dir: Path) -> dict[str, object]:
    """The version's rows as {drive: table without keyframe_id}."""
    t = read_rows(version_dir, read_manifest(version_dir))
    drives = np.asarray(t.column("drive").to_pylist())
    return {d: t.filter(drives == d).drop(["keyframe_id"]) for d in sorted(set(drives))}


class _Counting:
    """An encoder wrapper that counts the depth images it encodes."""

    def __init__(self, enc):
        self.enc, self.encoded = enc, 0
        self.checksum, self.descriptor_dim, self.config = enc.checksum, enc.descriptor_dim, enc.config

    def encode_depth(self, x):
        self.encoded += len(x)
        return self.enc.encode_depth(x)

    def encode_rgb(self, x):
        return self.enc.encode_rgb(x)


def _enc(root: Path, model: str = "m0"):
    from stages.encoder.api import load_encoder

    return _Counting(load_encoder(root / "models" / model / "model.pt"))


def _build(root: Path, name: str, drives, enc, **kw):
    sets = [open_shard_set(d, root / "shards" / d) for d in drives]
    return build_map(sets, enc, root / "maps" / name, map_name=name, model_name="m0", batch_size=4, **kw)


def test_add_copies_rows_byte_for_byte_and_rebuild_gives_the_same_bytes(ws, capsys):
    maps = ws / "maps" / "city"
    assert _cli(ws, "--name", "city", "--drives", "a,b", "--model", "m0", capsys=capsys)[0] == 0
    code, out, err = _cli(ws, "--name", "city", "--add-drives", "c", capsys=capsys)
    assert code == 0, err
    assert "encoded: c; reused: a, b" in out
    v1, v2 = maps / "v0001", maps / "v0002"
    m2 = read_manifest(v2)
    assert (m2.drives, m2.reused_drives, m2.parent_version, m2.keyframe_count) == (["a", "b", "c"], ["a", "b"], "v0001", 2 * 24)  # 24 keyframes x the default two views
    assert m2.drive_added["a"]["version"] == "v0001" and m2.drive_added["c"]["version"] == "v0002"
    r1, r2 = _rows(v1), _rows(v2)
    for d in ("a", "b"):  # every column but the renumbered keyframe_id is the same bytes
        assert r2[d].equals(r1[d])
    ids = read_rows(v2, m2).column("keyframe_id").to_pylist()
    assert ids == list(range(2 * 24))
    # a reused drive's rows file is the parent's file itself (a hard link): nothing of it was written
    for d in ("a", "b"):
        assert os.stat(v2 / f"rows-{d}.parquet").st_ino == os.stat(v1 / f"rows-{d}.parquet").st_ino
        assert m2.sha256[f"rows-{d}.parquet"] == read_manifest(v1).sha256[f"rows-{d}.parquet"]
    assert os.stat(v2 / "rows-c.parquet").st_nlink == 1
    assert sorted(p.name for p in v2.iterdir()) == ["manifest.json", "rows-a.parquet", "rows-b.parquet", "rows-c.parquet"]
    # a full rebuild of the same inputs publishes a new version holding identical descriptor bytes
    code, out, err = _cli(ws, "--name", "city", "--rebuild", capsys=capsys)
    assert code == 0, err
    m3 = read_manifest(maps / "v0003")
    assert m3.reused_drives == [] and m3.fingerprint == m2.fingerprint
    r3 = _rows(maps / "v0003")
    for d in ("a", "b", "c"):
        assert r3[d].equals(r2[d])
        assert r3[d].column("descriptor").combine_chunks().values.to_numpy().tobytes() == \
            r2[d].column("descriptor").combine_chunks().values.to_numpy().tobytes()
    for d in ("a", "b", "c"):  # the rebuild's files (encoded afresh, not linked) hold the incremental's bytes
        assert os.stat(maps / "v0003" / f"rows-{d}.parquet").st_nlink == 1
        assert (maps / "v0003" / f"rows-{d}.parquet").read_bytes() == (v2 / f"rows-{d}.parquet").read_bytes()
    lm = open_map(maps / "v0003")
    q = _enc(ws).encode_depth(np.stack([place_depth(p) for p in (3, 22, 45)]))
    # two views a keyframe (rows 2k: yaw 0, 2k + 1: yaw 180): a rows 0-19, b 20-31, c 32-47
    assert list(lm.search(q, 1)[1][:, 0]) == [2 * 3, 2 * 12, 2 * 21]


def test_only_new_or_changed_drives_are_encoded(ws, tmp_path):
    enc = _enc(ws)
    _build(ws, "enc", ["a", "b"], enc)
    assert enc.encoded == 16
    enc.encoded = 0
    _build(ws, "enc", ["a", "b", "c"], enc)
    assert enc.encoded == 8  # c only
    # drive b re-ingested with other content: only b is encoded again
    shards = tmp_path / "ws2"
    import shutil

    shutil.copytree(ws / "shards", shards / "shards")
    write_drive(shards / "shards", "b", list(range(60, 67)))
    sets = [open_shard_set(d, shards / "shards" / d) for d in ("a", "b", "c")]
    enc.encoded = 0
    r = build_map(sets, enc, ws / "maps" / "enc", map_name="enc", model_name="m0", batch_size=4)
    m = read_manifest(ws / "maps" / "enc" / r.version)
    assert enc.encoded == 7 and m.reused_drives == ["a", "c"] and m.keyframe_count == 25
    # another model: nothing is reusable
    enc1 = _enc(ws, "m1")
    r = _build(ws, "enc", ["a", "b", "c"], enc1)
    assert enc1.encoded == 24 and read_manifest(ws / "maps" / "enc" / r.version).reused_drives == []
    # another batch size changes the last bits of some descriptors: a drive is re-encoded, not copied
    enc1.encoded = 0
    sets = [open_shard_set(d, ws / "shards" / d) for d in ("a", "c")]
    r = build_map(sets, enc1, ws / "maps" / "enc", map_name="enc", model_name="m1", batch_size=5)
    assert enc1.encoded == 18 and read_manifest(ws / "maps" / "enc" / r.version).reused_drives == []


def test_remove_drives_and_clear_refusals(ws, capsys):
    assert _cli(ws, "--name", "rm", "--drives", "a,b,c", "--model", "m0", capsys=capsys)[0] == 0
    code, out, err = _cli(ws, "--name", "rm", "--remove-drives", "b", capsys=capsys)
    assert code == 0, err
    m = read_manifest(ws / "maps" / "rm" / "v0002")
    assert (m.drives, m.reused_drives, m.keyframe_count) == (["a", "c"], ["a", "c"], 2 * 18)  # x the default two views
    r1, r2 = _rows(ws / "maps" / "rm" / "v0001"), _rows(ws / "maps" / "rm" / "v0002")
    assert r2["a"].equals(r1["a"]) and r2["c"].equals(r1["c"]) and "b" not in r2
    code, _, err = _cli(ws, "--name", "rm", "--remove-drives", "b", capsys=capsys)
    assert code == 2 and "drive(s) b not in map rm v0002 (drives: a, c)" in err
    code, _, err = _cli(ws, "--name", "rm", "--remove-drives", "a,c", capsys=capsys)
    assert code == 2 and "leaves map rm without drives" in err
    code, _, err = _cli(ws, "--name", "rm", "--drives", "a", "--add-drives", "b", capsys=capsys)
    assert code == ConfigError.exit_code and "use either --drives" in err
    code, _, err = _cli(ws, "--name", "none", "--remove-drives", "a", capsys=capsys)
    assert code == WorkspaceError.exit_code and "has no version yet, nothing to remove" in err
    code, _, err = _cli(ws, "--name", "rm", "--add-drives", "zz", capsys=capsys)
    assert code == WorkspaceError.exit_code and "drive(s) zz not in" in err
    # adding b back gives v0001's inputs again: CURRENT returns to v0001, no duplicate version
    code, out, _ = _cli(ws, "--name", "rm", "--add-drives", "b", capsys=capsys)
    assert code == 0 and "CURRENT switched to v0001 (same inputs)" in out
    code, out, _ = _cli(ws, "--name", "rm", "--add-drives", "b", capsys=capsys)
    assert code == 0 and "v0001 is up to date" in out
    assert list_versions(ws / "maps" / "rm") == ["v0001", "v0002"] and current_version(ws / "maps" / "rm") == "v0001"


def _pca_A(index) -> np.ndarray:
    import faiss

    lt = faiss.downcast_VectorTransform(index.chain.at(0))
    return faiss.vector_to_array(lt.A)


def test_compact_index_kept_within_2x_growth_then_retrained(ws):
    enc = _enc(ws)
    kw = {"index_kind": "compact", "compact_dim": 4}
    r1 = _build(ws, "cmp", ["a"], enc, **kw)  # 10 rows trained
    r2 = _build(ws, "cmp", ["a", "b"], enc, **kw)  # 16 <= 20: PCA kept
    m2 = read_manifest(ws / "maps" / "cmp" / r2.version)
    assert (m2.index_trained_by, m2.index_trained_keyframes) == ("v0001", 10)
    l1, l2 = open_map(ws / "maps" / "cmp" / r1.version), open_map(ws / "maps" / "cmp" / r2.version)
    assert np.array_equal(_pca_A(l1.index), _pca_A(l2.index)) and l2.index.ntotal == 16
    q = enc.encode_depth(np.stack([place_depth(p) for p in (0, 9, 20, 25)]))
    assert list(l2.search(q, 1)[1][:, 0]) == [0, 9, 10, 15]
    r3 = _build(ws, "cmp", ["a", "b", "c"], enc, **kw)  # 24 > 2 x 10: retrained here
    m3 = read_manifest(ws / "maps" / "cmp" / r3.version)
    assert (m3.index_trained_by, m3.index_trained_keyframes) == (r3.version, 24)
    assert not np.array_equal(_pca_A(open_map(ws / "maps" / "cmp" / r3.version).index), _pca_A(l1.index))
    r4 = _build(ws, "cmp", ["a", "b", "c"], enc, retrain_index=True, **kw)  # on request, same inputs: new version
    m4 = read_manifest(ws / "maps" / "cmp" / r4.version)
    assert r4.created and (m4.index_trained_by, m4.reused_drives) == (r4.version, ["a", "b", "c"])


def test_stale_parent_is_refused_and_nothing_published(ws):
    enc = _enc(ws)
    _build(ws, "cas", ["a"], enc)
    _build(ws, "cas", ["a", "b"], enc)
    with pytest.raises(WorkspaceError, match=r"^map cas moved to v0002 while this build ran; run again$"):
        _build(ws, "cas", ["a", "c"], enc, parent_version="v0001")
    assert list_versions(ws / "maps" / "cas") == ["v0001", "v0002"] and current_version(ws / "maps" / "cas") == "v0002"
    assert not [p for p in (ws / "maps" / "cas").iterdir() if p.name.startswith(".tmp-")]


_LEASE_SCRIPT = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {repo!r})
    from stages.index.loaded import open_map
    lm = open_map({folder!r})
    print("OPEN", flush=True)
    time.sleep(120)
""")


def test_prune_keeps_current_and_versions_in_use(ws, capsys):
    enc = _enc(ws)
    for drives in (["a"], ["a", "b"], ["a", "b", "c"], ["b", "c"]):
        _build(ws, "pr", drives, enc)
    maps = ws / "maps" / "pr"
    held = open_map(maps / "v0001")  # a localize holding v0001
    proc = subprocess.Popen([sys.executable, "-c", _LEASE_SCRIPT.format(repo=str(REPO), folder=str(maps / "v0002"))],
                            stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert proc.stdout.readline().strip() == "OPEN"
        (maps / "CURRENT").write_text("v0003\n")  # CURRENT need not be the newest
        r = prune_versions(maps, keep=1)
        assert (r.removed, r.kept_in_use, r.kept_current) == ([], ["v0001", "v0002"], "v0003")
    finally:
        os.kill(proc.pid, signal.SIGKILL)  # a killed reader leaves no lease behind
        proc.wait(timeout=30)
    r = prune_versions(maps, keep=1)
    assert (r.removed, r.kept_in_use) == (["v0002"], ["v0001"])
    assert list_versions(maps) == ["v0001", "v0003", "v0004"] and held.index.ntotal == 10
    held.lease.close()
    code, out, err = _cli(ws, "maps", "prune", "pr", "--keep", "1", "--workspace", str(ws), capsys=capsys)
    assert code == 0 and "removed v0001; CURRENT v0003" in out, err
    assert list_versions(maps) == ["v0003", "v0004"]
    with pytest.raises(InputError, match=r"--keep 0: keep at least 1 version"):
        prune_versions(maps, keep=0)
    with pytest.raises(InputError, match="was removed or never finished"):
        open_map(maps / "v0002")
    from stages.index.locks import try_exclusive

    fd = try_exclusive(maps / "v0003")  # what prune holds while it removes a version
    try:
        with pytest.raises(InputError, match=r"v0003: the map version is being pruned; use another version"):
            open_map(maps / "v0003")
    finally:
        os.close(fd)
    assert open_map(maps / "v0003").index.ntotal == 24


def test_diff_and_show_list_drives_counts_and_dates(ws, capsys):
    enc = _enc(ws)
    _build(ws, "df", ["a", "b"], enc)
    _build(ws, "df", ["a", "c"], enc)
    code, out, err = _cli(ws, "maps", "diff", "df@v0001", "df@v0002", "--workspace", str(ws), capsys=capsys)
    assert code == 0, err
    lines = {ln.split("  ")[0].strip(): ln for ln in out.splitlines()}
    assert "c" in lines["drives added"] and "b" in lines["drives removed"] and "+8 / -6" in lines["rows added / removed"]
    assert "16" in lines["rows (keyframe views)"] and "18" in lines["rows (keyframe views)"]
    code, out, err = _cli(ws, "maps", "show", "df", "--workspace", str(ws), capsys=capsys)
    assert code == 0, err
    row_a = next(ln for ln in out.splitlines() if ln.startswith("a "))
    row_c = next(ln for ln in out.splitlines() if ln.startswith("c "))
    assert row_a.split()[1:3] == ["10", "10"] and "1970-01-01T00:00:01+00:00" in row_a and "v0001" in row_a
    assert row_c.split()[1:3] == ["8", "8"] and "1970-01-01T00:00:08+00:00" in row_c and "v0002" in row_c


def test_damaged_files_of_a_kept_version_are_refused_not_reused(ws):
    import shutil

    enc = _enc(ws)
    for kind in ("flat", "compact"):
        name = f"rot-{kind}"
        kw = {"index_kind": kind, "compact_dim": 4}
        v1 = ws / "maps" / name / _build(ws, name, ["a"], enc, **kw).version
        m1 = read_manifest(v1)
        rows = v1 / m1.drive_files["a"]
        good = rows.read_bytes()
        data = bytearray(good)
        data[len(data) // 2] ^= 0x10  # bit rot in CURRENT's rows
        rows.write_bytes(bytes(data))
        # the same inputs again ("up to date") and a version that would copy drive a's rows: both refused
        for drives in (["a"], ["a", "b"]):
            with pytest.raises(InputError, match=rf"{rows.name}: content does not match the map manifest \(sha256\); the "
                                                 r"map is corrupt, rebuild it; `modalink build-map --rebuild`"):
                _build(ws, name, drives, enc, **kw)
        assert list_versions(ws / "maps" / name) == ["v0001"]
        if kind == "compact":  # a trained index kept from CURRENT (16 rows <= 2 x 10) is checked too
            index = v1 / m1.files["index"]
            rows.write_bytes(good)
            index_good = index.read_bytes()
            flipped = bytearray(index_good)
            flipped[len(flipped) // 2] ^= 0x10
            index.write_bytes(bytes(flipped))
            with pytest.raises(InputError, match=rf"{index.name}: content does not match the map manifest"):
                _build(ws, name, ["a", "b"], enc, **kw)
            index.write_bytes(index_good)
            rows.write_bytes(bytes(data))
        # without the check (--no-verify) the damaged rows are linked into the next version as they are
        v2 = ws / "maps" / name / _build(ws, name, ["a", "b"], enc, verify_reused=False, **kw).version
        assert (v2 / m1.drive_files["a"]).read_bytes() == bytes(data)
        shutil.rmtree(v2)
        (ws / "maps" / name / "CURRENT").write_text("v0001\n")
        rebuilt = _build(ws, name, ["a", "b"], enc, rebuild=True, **kw)  # the remedy the line names
        assert rebuilt.created and open_map(ws / "maps" / name / rebuilt.version).index.ntotal == 16


def test_prune_removes_a_damaged_version_but_not_a_folder_that_is_not_a_version(ws, capsys):
    enc = _enc(ws)
    for drives in (["a"], ["a", "b"]):
        _build(ws, "prd", drives, enc)
    maps = ws / "maps" / "prd"
    (maps / "v0001" / "manifest.json").write_text("{ not json")  # what `build-map --rebuild` replaced
    code, out, err = _cli(ws, "maps", "prune", "prd", "--keep", "1", "--dry-run", "--workspace", str(ws), capsys=capsys)
    assert code == 0 and "would remove v0001 (damaged); CURRENT v0002" in out, err
    code, out, err = _cli(ws, "maps", "prune", "prd", "--keep", "1", "--workspace", str(ws), capsys=capsys)
    assert code == 0 and "removed v0001 (damaged); CURRENT v0002" in out, err
    assert list_versions(maps) == ["v0002"]
    stray = maps / "v0000"  # a folder named like a version, without a map manifest: not ours to delete
    stray.mkdir()
    (stray / "notes.txt").write_text("keep me")
    assert prune_versions(maps, keep=1).removed == []
    assert (stray / "notes.txt").read_text() == "keep me"


def test_retrain_index_remakes_current_with_its_drives_model_and_index(ws, capsys):
    code, out, err = _cli(ws, "--name", "rt", "--drives", "a", "--model", "m0", "--index", "compact",
                          "--set", "map.compact_dim=4", capsys=capsys)
    assert code == 0, err
    # the workspace holds drives a, b, c and models m0, m1: --retrain-index alone must not take them all
    code, out, err = _cli(ws, "--name", "rt", "--retrain-index", "--set", "map.compact_dim=4", capsys=capsys)
    assert code == 0, err
    v = read_manifest(ws / "maps" / "rt" / current_version(ws / "maps" / "rt"))
    assert (v.version, v.drives, v.model_name, v.index["kind"]) == ("v0002", ["a"], "m0", "compact")
    assert (v.index_trained_by, v.reused_drives) == ("v0002", ["a"])
