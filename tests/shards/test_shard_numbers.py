"""A crafted shard part (a valid Parquet, the manifest resealed over it) holding a NaN pose, NaN intrinsics or a
depth scale that is not > 0 is one line naming the part, column and row (exit 2), not a NaN map or a
LinAlgError (exit 70)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from index.map_fixtures import manifest_parts, tiny_model, write_drive  # noqa: E402

from schemas.versioning import SEAL_KEY, seal  # noqa: E402


def _craft(folder: Path, column: str, row: int, value: float) -> Path:
    """Rewrite part-00000 with ``column`` of ``row`` set to ``value`` (every entry of a matrix), keeping its
    schema metadata, and reseal the shard-set manifest over the new part: a crafted file, not a damaged one."""
    part = folder / "part-00000.parquet"
    table = pq.read_table(part)
    values = table.column(column).to_pylist()
    values[row] = [value] * len(values[row]) if isinstance(values[row], list) else value
    i = table.schema.get_field_index(column)
    table = table.set_column(i, table.schema.field(i), pa.array(values, type=table.schema.field(i).type))
    pq.write_table(table, part, compression="zstd")
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest.pop(SEAL_KEY, None)
    manifest["parts"] = manifest_parts(sorted(folder.glob("part-*.parquet")))
    (folder / "manifest.json").write_text(json.dumps(seal(manifest), indent=2, sort_keys=True) + "\n")
    return part


@pytest.mark.parametrize("column, value, want", [
    ("T_world_cam", float("nan"), "NaN or inf"),
    ("T_world_cam", float("inf"), "NaN or inf"),
    ("K", float("nan"), "NaN or inf"),
    ("depth_scale_m", 0.0, "a value that is not a number > 0"),
    ("depth_scale_m", float("nan"), "a value that is not a number > 0"),
])
def test_a_crafted_part_with_unusable_numbers_is_refused(run_cli, tmp_path, column, value, want):
    ws = tmp_path / "ws"
    folder = write_drive(ws / "shards", "d", list(range(6)))
    tiny_model(ws / "models" / "m" / "model.pt")
    part = _craft(folder, column, 2, value)
    code, _, err = run_cli("build-map", "--model", "m", "--name", "x", "--drives", "d")
    assert code == 2 and err.count("\n") == 1, err
    assert err == (f"modalink: error: {part}: column {column}, row group 0, row 2: {want} (a damaged or crafted "
                   "part); re-ingest the drive\n")
    assert not list((ws / "maps").glob("x/v*"))
