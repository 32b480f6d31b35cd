"""Map versioning: immutable vNNNN, atomic CURRENT, fingerprint no-op, a kill -9 mid-build, hostile manifests."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from schemas.errors import InputError, WorkspaceError
from schemas.versioning import seal
from stages.index.build import build_map, open_shard_set
from stages.index.layout import read_rows
from stages.index.loaded import open_map, read_descriptors_meta
from stages.index.store import current_version, list_versions, resolve
from tests.index.map_fixtures import place_depth, tiny_model, write_drive

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("ws")
    write_drive(root / "shards", "d0", list(range(12)))
    write_drive(root / "shards", "d1", list(range(20, 26)))
    tiny_model(root / "models" / "m0" / "model.pt", seed=0)
    tiny_model(root / "models" / "m1" / "model.pt", seed=1)
    return root


def _sets(root: Path, drives=("d0",)):
    return [open_shard_set(d, root / "shards" / d) for d in drives]


def _build(root: Path, drives=("d0",), model="m0", kind="flat", progress=None):
    from stages.encoder.api import load_encoder

    enc = load_encoder(root / "models" / model / "model.pt")
    return build_map(_sets(root, drives), enc, root / "maps" / "default", map_name="default", model_name=model,
                     index_kind=kind, batch_size=4, on_progress=progress)


def test_versions_fingerprint_and_contents(ws):
    seen = []
    r1 = _build(ws, progress=seen.append)
    assert (r1.version, r1.created) == ("v0001", True)
    assert seen == [4, 4, 4]
    assert _build(ws).created is False  # same inputs: no-op
    assert current_version(ws / "maps" / "default") == "v0001"
    r2 = _build(ws, model="m1")  # a new model -> v0002
    r3 = _build(ws, drives=("d0", "d1"), model="m1")  # new shards -> v0003
    assert (r2.version, r3.version) == ("v0002", "v0003")
    assert list_versions(ws / "maps" / "default") == ["v0001", "v0002", "v0003"]
    folder, m = resolve(ws / "maps", None)
    assert (folder.name, m.keyframe_count, m.drives, m.descriptor_dim) == ("v0003", 18, ["d0", "d1"], 1280 + 256)
    assert m.shard_sets["d1"]["counts"]["keyframes"] == 6 and m.model_name == "m1" and m.preset == "tiny"
    assert m.index["kind"] == "flat" and m.world_frame == "map"
    lm = open_map(folder)
    np.testing.assert_allclose(lm.positions[:, 0], [5.0 * p for p in list(range(12)) + list(range(20, 26))])
    table = read_rows(folder, m)
    d = np.asarray(table.column("descriptor").to_pylist(), np.float32)
    assert read_descriptors_meta(folder / "rows-d1.parquet").num_rows == 6 == m.drive_rows["d1"]
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    scores, ids = lm.search(d, 1)
    assert np.array_equal(ids[:, 0], np.arange(18))  # each keyframe finds itself
    assert pq.ParquetFile(folder / "rows-d0.parquet").schema_arrow.metadata[b"modalink.schema"] == b"modalink.descriptors"
    # an explicit older version resolves too; the switch back to old inputs reuses v0001
    assert resolve(ws / "maps", "default@v0001")[1].model_name == "m0"
    back = _build(ws)
    assert (back.version, back.created, back.switched) == ("v0001", False, True)
    assert current_version(ws / "maps" / "default") == "v0001"


def test_compact_map(ws, tmp_path):
    from stages.encoder.api import load_encoder

    enc = load_encoder(ws / "models" / "m0" / "model.pt")
    r = build_map(_sets(ws, ("d0", "d1")), enc, tmp_path / "c", map_name="c", model_name="m0", index_kind="compact")
    lm = open_map(tmp_path / "c" / r.version)
    assert lm.spec.kind == "compact" and lm.spec.dim == 17 and lm.spec.factory == "PCA17,L2norm,FlatIP"
    q = enc.encode_depth(np.stack([place_depth(p) for p in (3, 22)]))
    assert list(lm.search(q, 1)[1][:, 0]) == [3, 14]


_KILL_SCRIPT = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {repo!r})
    from pathlib import Path
    import stages.index.store as store
    from stages.encoder.api import load_encoder
    from stages.index.build import build_map, open_shard_set
    root = Path({root!r})
    phase = {phase!r}
    def hold(*a, **k):
        print("HOLD", flush=True)
        time.sleep(120)
    if phase == "switch":
        store.set_current = hold  # killed after the version folder was renamed, before CURRENT moves
    progress = hold if phase == "encode" else None
    enc = load_encoder(root / "models" / "m1" / "model.pt")
    sets = [open_shard_set(d, root / "shards" / d) for d in ("d0", "d1")]
    build_map(sets, enc, root / "maps" / "k", map_name="k", model_name="m1", batch_size=4, on_progress=progress)
    print("DONE", flush=True)
""")


def _run_until_hold_and_kill(root: Path, phase: str, while_held=None) -> None:
    code = _KILL_SCRIPT.format(repo=str(REPO), root=str(root), phase=phase)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "HOLD", line
        if while_held is not None:
            while_held()  # a reader running while the build is mid-write
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


def test_kill_mid_build_leaves_no_half_version_and_rerun_completes(ws):
    from stages.encoder.api import load_encoder

    maps = ws / "maps" / "k"
    enc0 = load_encoder(ws / "models" / "m0" / "model.pt")
    build_map(_sets(ws), enc0, maps, map_name="k", model_name="m0")  # v0001 = CURRENT
    assert current_version(maps) == "v0001"

    def reader_sees_only_v0001():
        folder, m = resolve(ws / "maps", "k")
        assert (folder.name, m.keyframe_count) == ("v0001", 12)
        assert open_map(folder).index.ntotal == 12

    _run_until_hold_and_kill(ws, "encode", reader_sees_only_v0001)  # killed while descriptors are half written
    assert sorted(p.name for p in maps.iterdir() if p.name.startswith("v")) == ["v0001"]
    assert current_version(maps) == "v0001"
    assert any(p.name.startswith(".tmp-v0002.") for p in maps.iterdir())  # the dead writer's temp, invisible
    assert resolve(ws / "maps", "k")[0].name == "v0001"  # readers still get the complete version

    _run_until_hold_and_kill(ws, "switch", reader_sees_only_v0001)  # killed after the rename, before CURRENT moved
    assert list_versions(maps) == ["v0001", "v0002"] and current_version(maps) == "v0001"
    assert not any(p.name.startswith(".tmp-v0002.") for p in maps.iterdir())  # dead temp cleared by the rerun

    enc1 = load_encoder(ws / "models" / "m1" / "model.pt")
    r = build_map(_sets(ws, ("d0", "d1")), enc1, maps, map_name="k", model_name="m1")
    assert (r.version, r.created, r.switched) == ("v0002", False, True)
    assert current_version(maps) == "v0002" and open_map(maps / "v0002").manifest.keyframe_count == 18
    assert not (maps / "CURRENT.tmp").exists() and not [p for p in maps.iterdir() if p.name.startswith(".tmp-")]


def test_manifests_cannot_point_outside_their_folder(ws, tmp_path):
    import shutil

    src = ws / "maps" / "default" / "v0001"
    evil = tmp_path / "maps" / "evil"
    shutil.copytree(src, evil / "v0001")
    (evil / "CURRENT").write_text("v0001\n")
    m = json.loads((evil / "v0001" / "manifest.json").read_text())
    m["drive_files"]["d0"] = "../../../etc/passwd"
    (evil / "v0001" / "manifest.json").write_text(json.dumps(seal(m)))  # resealed: a crafted file, not an edit
    with pytest.raises(InputError, match=r"file name '\.\./\.\./\.\./etc/passwd' in the manifest points outside the map folder"):
        open_map(evil / "v0001")
    (evil / "CURRENT").write_text("../default/v0001\n")
    with pytest.raises(InputError, match=r"'\.\./default/v0001' is not a map version \(expected vNNNN"):
        resolve(tmp_path / "maps", "evil")
    with pytest.raises(InputError, match=r"is not a map version"):
        resolve(tmp_path / "maps", "evil@../x")
    with pytest.raises(WorkspaceError, match=r"map 'default' has no version v0009 \(have: v0001, v0002, v0003\)"):
        resolve(ws / "maps", "default@v0009")
    with pytest.raises(WorkspaceError, match=r"no map named 'nope'"):
        resolve(ws / "maps", "nope")
    # a swapped file is caught by the manifest's sha256
    good = tmp_path / "maps" / "good"
    shutil.copytree(src, good / "v0001")
    (good / "v0001" / "rows-d0.parquet").write_bytes((good / "v0001" / "rows-d0.parquet").read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(InputError, match=r"content does not match the map manifest \(sha256\)"):
        open_map(good / "v0001")
    (good / "v0001" / "rows-d0.parquet").unlink()  # a deleted file is said to be missing
    with pytest.raises(InputError, match=r"rows-d0.parquet: missing \(the map manifest lists it\); the map is corrupt"):
        open_map(good / "v0001")
