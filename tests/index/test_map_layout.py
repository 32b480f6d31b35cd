"""Map 3.0 layout: one rows file per drive, linked from the parent when the drive is reused, so an add
writes what the new drive adds; flat answers equal a rebuild's; compact codes per drive; 2.x maps read."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from schemas.errors import InputError
from schemas.map import DESCRIPTORS_NAME, INDEX_NAME, IndexSpec, descriptors_schema
from schemas.versioning import seal
from stages.index.build import build_map, open_shard_set
from stages.index.faiss_index import assemble_compact, build_compact, reduce_descriptors, save_index, train_inner, train_pca
from stages.index.layout import add_codes, read_rows
from stages.index.loaded import open_map
from stages.index.store import read_manifest
from stages.index.version_writer import drive_codes
from stages.io.atomic import sha256_file
from tests.index.map_fixtures import place_depth, workspace_of_drives

DRIVES = {"a": list(range(12)), "b": list(range(20, 32)), "c": list(range(40, 52)), "n": list(range(60, 64))}


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    root = workspace_of_drives(tmp_path_factory.mktemp("layout"), DRIVES)
    from stages.encoder.api import load_encoder

    return root, load_encoder(root / "models" / "m0" / "model.pt")


def _build(root: Path, enc, name: str, drives, **kw):
    sets = [open_shard_set(d, root / "shards" / d) for d in drives]
    r = build_map(sets, enc, root / "maps" / name, map_name=name, model_name="m0", batch_size=4, **kw)
    return root / "maps" / name / r.version


def _written_bytes() -> int | None:
    """Bytes this process has passed to write() so far (Linux /proc), or None elsewhere."""
    try:
        for line in Path("/proc/self/io").read_text().splitlines():
            if line.startswith("wchar:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _new_inodes(version: Path, parent: Path) -> dict[str, int]:
    """Files of ``version`` that are not ``parent``'s files (by inode) -> their sizes."""
    old = {os.stat(p).st_ino for p in parent.iterdir()}
    return {p.name: p.stat().st_size for p in version.iterdir() if os.stat(p).st_ino not in old}


@pytest.mark.parametrize("kind", ["flat", "compact"])
def test_an_add_links_reused_drives_and_writes_only_the_new_drive(ws, kind):
    root, enc = ws
    kw = {"index_kind": kind, "compact_dim": 8}
    v1 = _build(root, enc, f"add-{kind}", ["a", "b", "c"], **kw)
    before = _written_bytes()
    v2 = _build(root, enc, f"add-{kind}", ["a", "b", "c", "n"], **kw)
    written = None if before is None else _written_bytes() - before
    m1, m2 = read_manifest(v1), read_manifest(v2)
    assert m2.reused_drives == ["a", "b", "c"] and m2.drive_rows == {"a": 12, "b": 12, "c": 12, "n": 4}
    for d in ("a", "b", "c"):  # the parent's files themselves, with the parent's sha256 (not hashed again)
        name = f"rows-{d}.parquet"
        assert os.stat(v2 / name).st_ino == os.stat(v1 / name).st_ino and m2.sha256[name] == m1.sha256[name]
    new = _new_inodes(v2, v1)
    want = {"manifest.json", "rows-n.parquet"} | ({"codes-n.parquet"} if kind == "compact" else set())
    assert set(new) == want  # the compact index kept its PCA: index.faiss and the old codes are linked too
    rows_bytes = sum(s for n, s in new.items() if n != "manifest.json")
    total = sum(p.stat().st_size for p in v2.iterdir() if p.name != "manifest.json")
    assert rows_bytes < 0.25 * total  # 4 of 40 rows: a tenth of the bytes, plus Parquet's fixed overhead
    if written is not None:  # every byte written: the new drive's files, the manifest, a little bookkeeping
        assert written <= rows_bytes + new["manifest.json"] + 64 * 1024, (written, new)
    # the full rebuild writes all of it (and its rows files are the add's bytes)
    before = _written_bytes()
    v3 = _build(root, enc, f"add-{kind}", ["a", "b", "c", "n"], rebuild=True, **kw)
    if before is not None:
        assert _written_bytes() - before >= sum(p.stat().st_size for p in v3.iterdir() if p.name != "manifest.json")
    for d in "abcn":
        assert (v3 / f"rows-{d}.parquet").read_bytes() == (v2 / f"rows-{d}.parquet").read_bytes()


def test_flat_answers_of_an_add_equal_the_rebuilds(ws):
    root, enc = ws
    _build(root, enc, "eq", ["a", "c"])
    inc = _build(root, enc, "eq", ["a", "b", "c", "n"])  # b sorts between a and c: c's rows move
    reb = _build(root, enc, "eq", ["a", "b", "c", "n"], rebuild=True)
    a, b = open_map(inc), open_map(reb)
    rows = read_rows(inc, a.manifest)
    assert rows.column("keyframe_id").to_pylist() == list(range(40))
    assert rows.column("drive").to_pylist()[23:25] == ["b", "c"]  # after a (12) and b (12)
    q = np.concatenate([np.asarray(rows.column("descriptor").to_pylist(), np.float32),
                        enc.encode_depth(np.stack([place_depth(p) for p in (3, 25, 45, 61)]))])
    (sa, ia), (sb, ib) = a.search(q, 5), b.search(q, 5)
    assert np.array_equal(ia, ib) and np.array_equal(sa, sb)
    assert list(ia[-4:, 0]) == [3, 12 + 5, 24 + 5, 36 + 1]
    assert np.array_equal(a.drive, b.drive) and np.array_equal(a.pose, b.pose)


def test_compact_codes_added_by_list_equal_a_whole_ivf_build():
    """The code files' precomputed IVF lists fill an index that answers as one built in one go."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(900, 32)).astype(np.float32)
    spec = IndexSpec(kind="compact", input_dim=32, dim=8, factory="PCA8,L2norm,IVF6,Flat", nlist=6, nprobe=2, pca_train_samples=512)
    whole = build_compact(spec, x[:512], [x])
    pca = train_pca(spec, x[:512])
    template = assemble_compact(spec, pca, train_inner(spec, reduce_descriptors(pca, x)))
    for chunk in (x[:300], x[300:310], x[310:]):  # three drives
        add_codes(template, *drive_codes(template, chunk))
    assert template.ntotal == whole.ntotal == 900
    q = rng.normal(size=(50, 32)).astype(np.float32)
    (s1, i1), (s2, i2) = whole.search(q, 4), template.search(q, 4)
    assert np.array_equal(i1, i2) and np.allclose(s1, s2, atol=1e-6)
    with pytest.raises(InputError, match=r"name IVF lists outside 0\.\.5; the map is corrupt"):
        add_codes(template, np.array([6]), np.zeros((1, 8), np.float32))


def _as_2_2(version: Path, out: Path) -> Path:
    """The same map version in the 2.2 layout main wrote: one descriptors.parquet (global keyframe_id) and
    the whole faiss index, manifest 2.2 without per-drive files."""
    m = read_manifest(version)
    out.mkdir(parents=True)
    rows = read_rows(version, m)
    pq.write_table(rows.cast(descriptors_schema(m.descriptor_dim)), out / DESCRIPTORS_NAME, compression="zstd")
    lm = open_map(version)
    save_index(lm.index, out / INDEX_NAME)
    lm.lease.close()
    doc = m.to_dict()
    for k in ("drive_files", "drive_rows", "code_files"):
        doc.pop(k)
    doc.update(schema_version="2.2", files={"descriptors": DESCRIPTORS_NAME, "index": INDEX_NAME},
               sha256={n: sha256_file(out / n) for n in (DESCRIPTORS_NAME, INDEX_NAME)})
    (out / "manifest.json").write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return out


@pytest.mark.parametrize("kind", ["flat", "compact"])
def test_a_2_2_map_reads_and_its_next_version_copies_its_rows_once(ws, kind, capsys):
    root, enc = ws
    kw = {"index_kind": kind, "compact_dim": 8}
    src = _build(root, enc, f"src-{kind}", ["a", "b"], **kw)
    maps = root / "maps" / f"old-{kind}"
    old = _as_2_2(src, maps / "v0001")
    (maps / "CURRENT").write_text("v0001\n")
    lo, ln = open_map(old), open_map(src)
    q = enc.encode_depth(np.stack([place_depth(p) for p in (2, 21, 30)]))
    assert np.array_equal(lo.search(q, 3)[1], ln.search(q, 3)[1]) and read_manifest(old).schema_version == "2.2"
    from pipeline.cli import main

    assert main(["maps", "show", f"old-{kind}", "--workspace", str(root)]) == 0
    from stages.index.housekeeping import drive_rows

    assert [(r.drive, r.rows, r.keyframes) for r in drive_rows(old, read_manifest(old))] == [("a", 12, 12), ("b", 12, 12)]
    calls = []

    class Counting:
        checksum, descriptor_dim, config = enc.checksum, enc.descriptor_dim, enc.config

        def encode_depth(self, x):
            calls.append(len(x))
            return enc.encode_depth(x)

    v2 = _build(root, Counting(), f"old-{kind}", ["a", "b", "n"], **kw)
    m2 = read_manifest(v2)
    assert sum(calls) == 4 and m2.reused_drives == ["a", "b"] and m2.schema_version == "3.2"
    assert m2.drive_files == {d: f"rows-{d}.parquet" for d in "abn"} and not (v2 / DESCRIPTORS_NAME).exists()
    assert (m2.index_trained_by == "v0001") == (kind == "compact")
    r_old, r_new = read_rows(old, read_manifest(old)), read_rows(v2, m2)
    assert r_new.slice(0, 24).equals(r_old)  # a and b copied, every column's values as stored
    v3 = _build(root, enc, f"old-{kind}", ["a", "b", "n", "c"], **kw)  # from 3.0 on: linked
    assert os.stat(v3 / "rows-a.parquet").st_ino == os.stat(v2 / "rows-a.parquet").st_ino
    lm = open_map(v3)
    assert lm.index.ntotal == 40 and list(lm.search(q, 1)[1][:, 0]) == [2, 13, 22]


def test_verify_catches_a_tampered_linked_file_and_missing_pieces(ws, capsys):
    root, enc = ws
    from pipeline.cli import main

    v1 = _build(root, enc, "ver", ["a", "b"], index_kind="compact", compact_dim=8)
    v2 = _build(root, enc, "ver", ["a", "b", "n"], index_kind="compact", compact_dim=8)
    capsys.readouterr()
    assert main(["maps", "verify", "ver", "--workspace", str(root)]) == 0
    out = capsys.readouterr().out
    assert "map ver v0002: 7 files match the manifest's sha256; 28 rows of 3 drive(s) indexed" in out  # 3 rows, 3 codes, index
    bad = root / "maps" / "bad"
    shutil.copytree(root / "maps" / "ver", bad)
    p = bad / "v0002" / "codes-a.parquet"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    assert main(["maps", "verify", "bad", "--workspace", str(root)]) != 0
    assert "codes-a.parquet: content does not match the map manifest (sha256); the map is corrupt" in capsys.readouterr().err
    doc = json.loads((bad / "v0001" / "manifest.json").read_text())
    doc["sha256"].pop("rows-b.parquet")
    (bad / "v0001" / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"v0001/manifest\.json: its content does not match its content_sha256 "
                                         r"\(the file was edited after it was written\); rebuild the map"):
        open_map(bad / "v0001")
    (bad / "v0001" / "manifest.json").write_text(json.dumps(seal(doc)))  # resealed: the table itself is checked
    with pytest.raises(InputError, match=r"no sha256 for rows-b\.parquet; the map is corrupt, rebuild it"):
        open_map(bad / "v0001")
    (bad / "v0002" / "rows-n.parquet").unlink()
    with pytest.raises(InputError, match=r"rows-n\.parquet: missing; the map version is incomplete or damaged"):
        open_map(bad / "v0002", verify=False)
    assert v1.name == "v0001" and v2.name == "v0002"


def test_add_drives_hashes_only_the_parts_it_encodes(ws, tmp_path, capsys):
    root, _enc = ws
    from pipeline.cli import main

    w = tmp_path / "w"
    shutil.copytree(root / "shards", w / "shards")
    shutil.copytree(root / "models", w / "models")
    run = ["build-map", "--workspace", str(w), "--name", "t", "--model", "m0"]
    assert main([*run, "--drives", "a,b"]) == 0
    part = sorted((w / "shards" / "a").glob("part-*.parquet"))[0]
    data = bytearray(part.read_bytes())
    data[len(data) // 3] ^= 0xFF  # same size: only the sha256 can tell
    part.write_bytes(bytes(data))
    capsys.readouterr()
    assert main([*run, "--add-drives", "n"]) == 0  # a's rows are reused: its parts are not read
    assert "encoded: n; reused: a, b" in capsys.readouterr().out
    assert main([*run, "--rebuild"]) != 0  # re-encoding a reads its parts: the sha256 check refuses them
    assert f"{part.name} has sha256 " in capsys.readouterr().err


def test_without_hard_links_the_parents_files_are_copied(ws, monkeypatch):
    root, enc = ws
    import errno

    import stages.index.version_writer as vw

    v1 = _build(root, enc, "nolink", ["a", "b"], index_kind="compact", compact_dim=8)

    def refuse(src, dst):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    monkeypatch.setattr(vw.os, "link", refuse)
    v2 = _build(root, enc, "nolink", ["a", "b", "n"], index_kind="compact", compact_dim=8)
    for name in ("rows-a.parquet", "rows-b.parquet", "codes-a.parquet", "index.faiss"):
        assert os.stat(v2 / name).st_ino != os.stat(v1 / name).st_ino
        assert (v2 / name).read_bytes() == (v1 / name).read_bytes()
    lm = open_map(v2)  # the copies verify against the parent's sha256
    assert lm.index.ntotal == 28 and lm.manifest.reused_drives == ["a", "b"]
