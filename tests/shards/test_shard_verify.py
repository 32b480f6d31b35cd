"""Every reader of a shard set checks its parts against the manifest, reads exactly the listed parts, and
names a corrupt page or cell (file, column, row group) in one line."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import fixtures_logs as fx  # noqa: E402
from index.map_fixtures import tiny_model, write_drive  # noqa: E402

from pipeline.config import build_config, preset  # noqa: E402
from pipeline.workspace import Workspace  # noqa: E402
from schemas.errors import InputError  # noqa: E402
from stages.index.build import build_map, open_shard_set  # noqa: E402
from stages.ingest.run import ingest_log  # noqa: E402
from stages.shards.reader import iter_records, list_parts  # noqa: E402
from stages.shards.writer import write_part  # noqa: E402
from stages.training.api import TrainPaths, train  # noqa: E402
from stages.training.dataset import KeyframeStore  # noqa: E402

REINGEST = r"; re-ingest the drive: `modalink ingest LOG --drive-id small`$"


@pytest.fixture
def ws(tmp_path):
    root = tmp_path / "ws"  # the run_cli fixture's workspace
    write_drive(root / "shards", "small", list(range(10)))  # parts of 8 + 2 rows
    write_drive(root / "shards", "other", list(range(30, 82)))  # 52 keyframes
    tiny_model(root / "models" / "m" / "model.pt")
    return root


def verify_shard_set(folder: Path, **kw):
    from stages.shards.verify import verify_shard_set as verify

    return verify(folder, **kw)


def _encoder(root: Path):
    from stages.encoder.api import load_encoder

    return load_encoder(root / "models" / "m" / "model.pt")


def flip_in_column(part: Path, column: str, row_group: int = 0) -> None:
    """Flip one bit in the middle of ``column``'s pages of ``row_group`` (size unchanged)."""
    md = pq.read_metadata(part).row_group(row_group)
    col = next(md.column(i) for i in range(md.num_columns) if md.column(i).path_in_schema == column)
    start = col.dictionary_page_offset or col.data_page_offset
    data = bytearray(part.read_bytes())
    data[start + col.total_compressed_size // 2] ^= 0x04
    part.write_bytes(bytes(data))


def test_part_copied_from_another_drive_is_refused_by_every_reader(ws, run_cli):
    small = ws / "shards" / "small"
    assert run_cli("build-map", "--drives", "small", "--model", "m", "--name", "s")[0] == 0
    shutil.copyfile(ws / "shards" / "other" / "part-00000.parquet", small / "part-00001.parquet")
    msg = r"^drive small: part-00001.parquet has 8 rows, the manifest says 2 \(.*small\)" + REINGEST
    for sha in (True, False):
        with pytest.raises(InputError, match=msg):
            open_shard_set("small", small, verify_sha256=sha)
        with pytest.raises(InputError, match=msg):
            train(preset("tiny"), TrainPaths((("small", Workspace(ws).shard_dir("small")),), ws / "models" / "t" / "model.pt"),
                  verify_sha256=sha)
    # The existing map is not "up to date" any more, and no new map is built from the other drive's rows.
    code, out, err = run_cli("build-map", "--drives", "small", "--model", "m", "--name", "s")
    assert code == 2 and out == "" and err.count("\n") == 1
    assert err.startswith("modalink: error: drive small: part-00001.parquet has 8 rows, the manifest says 2")
    code, _, err = run_cli("train", "--drives", "small", "--name", "t", "--no-verify")
    assert code == 2 and "drive small: part-00001.parquet has 8 rows" in err and err.count("\n") == 1


def test_same_size_tamper_is_caught_by_sha256_and_no_verify_skips_only_that(ws):
    part = ws / "shards" / "small" / "part-00000.parquet"
    flip_in_column(part, "travelled_m")
    with pytest.raises(InputError, match=r"^drive small: part-00000.parquet has sha256 [0-9a-f]{16}\.\.\., "
                                         r"the manifest says [0-9a-f]{16}\.\.\. \(.*\)" + REINGEST):
        verify_shard_set(part.parent)
    assert len(verify_shard_set(part.parent, check_sha256=False).parts) == 2  # names, rows, sizes all match


def test_missing_part_and_foreign_manifest(ws):
    small = ws / "shards" / "small"
    shutil.copyfile(ws / "shards" / "other" / "manifest.json", small / "manifest.json")
    with pytest.raises(InputError, match=r"^drive small: the manifest is drive 'other''s"):
        verify_shard_set(small)
    write_drive(ws / "shards", "small", list(range(10)))
    (small / "part-00001.parquet").unlink()
    with pytest.raises(InputError, match=r"^drive small: part-00001.parquet is listed in the manifest but missing"):
        verify_shard_set(small)


def test_extra_part_is_not_read_and_is_warned_about(ws, run_cli):
    small = ws / "shards" / "small"
    shutil.copyfile(ws / "shards" / "other" / "part-00000.parquet", small / "part-00099.parquet")
    s = open_shard_set("small", small)
    assert [p.name for p in s.parts] == ["part-00000.parquet", "part-00001.parquet"]
    assert s.warnings == [f"drive small: part-00099.parquet in {small} not listed in the manifest; not read"]
    result = build_map([s], _encoder(ws), ws / "maps" / "s", map_name="s", model_name="m")
    from stages.index.loaded import open_map

    assert open_map(ws / "maps" / "s" / result.version).manifest.keyframe_count == 10
    code, out, err = run_cli("build-map", "--drives", "small", "--model", "m", "--name", "s2")
    assert code == 0 and "part-00099.parquet" in err and "10 keyframes x 2 views (0, 180 deg) from 1 drive(s)" in out


def test_bit_flip_in_depth_page_names_file_column_and_row_group(ws, run_cli):
    part = ws / "shards" / "small" / "part-00000.parquet"
    flip_in_column(part, "depth_png")
    # Verification (default) sees the changed bytes first ...
    code, _, err = run_cli("build-map", "--drives", "small", "--model", "m")
    assert code == 2 and "drive small: part-00000.parquet has sha256" in err
    # ... and without it the page CRC names the cell's place.
    code, out, err = run_cli("build-map", "--drives", "small", "--model", "m", "--no-verify")
    assert code == 2 and err.count("\n") == 1
    assert err.startswith(f"modalink: error: {part}: column depth_png, row group 0: corrupt data (")
    assert "re-ingest the drive" in err
    store = KeyframeStore([part], preset("tiny").model)
    with pytest.raises(InputError, match=r"part-00000.parquet: column depth_png, row group 0: corrupt data"):
        store.get(0)


def test_bit_flip_in_rgb_page_stops_train_and_not_build_map(ws, run_cli):
    part = ws / "shards" / "small" / "part-00000.parquet"
    flip_in_column(part, "rgb_png")
    store = KeyframeStore([part], preset("tiny").model)
    with pytest.raises(InputError, match=r"part-00000.parquet: column rgb_png, row group 0: corrupt data \("):
        store.get(3)
    code, out, err = run_cli("build-map", "--drives", "small", "--model", "m", "--no-verify")
    assert code == 0 and "10 keyframes" in out  # the map reads depth only: nothing corrupt is used


def test_corrupt_png_cell_in_an_intact_page_is_named(ws):
    part = ws / "shards" / "small" / "part-00001.parquet"
    rows = pq.read_table(part).to_pylist()
    png = bytearray(rows[1]["rgb_png"])
    png[len(png) // 2] ^= 0x01
    rows[1]["rgb_png"] = bytes(png)
    write_part(part, rows)
    store = KeyframeStore([part], preset("tiny").model)
    with pytest.raises(InputError, match=r"part-00001.parquet: column rgb_png, row group 0: a shard PNG cell is "
                                         r"corrupt \(CRC mismatch in the 'IDAT' chunk at byte \d+\); re-run ingest"):
        store.get(0)


def test_ingest_remakes_a_tampered_set_instead_of_calling_it_up_to_date(tmp_path):
    cfg = build_config("tiny", None, ["fov.out_width=16", "fov.out_height=8", "fov.lidar_max_elevation_deg=60"])
    log = fx.write_mcap_drive(tmp_path / "a.mcap", n_frames=23)
    other = fx.write_mcap_drive(tmp_path / "b.mcap", n_frames=60, speed_mps=5.0)
    a = ingest_log(log, tmp_path / "shards" / "a", cfg, "a")
    b = ingest_log(other, tmp_path / "shards" / "b", cfg, "b")
    good = [r.frame_index for r in iter_records(list_parts(a.shard_dir))]
    shutil.copyfile(b.shard_dir / "part-00000.parquet", a.shard_dir / "part-00000.parquet")
    again = ingest_log(log, a.shard_dir, cfg, "a")
    assert not again.up_to_date
    assert again.remade_reason.startswith("part-00000.parquet has 6 rows, the manifest says 5")
    assert [r.frame_index for r in iter_records(list_parts(a.shard_dir))] == good
    assert ingest_log(log, a.shard_dir, cfg, "a").up_to_date
    assert pq.read_metadata(a.shard_dir / "part-00000.parquet").num_rows == 5
    assert np.isfinite([r.travelled_m for r in iter_records([a.shard_dir / "part-00000.parquet"])]).all()
