"""A poses.parquet with a flipped bit in its values is refused (each page carries its CRC), not evaluated or
exported as other numbers; a file written without CRCs (older modalink) still reads."""
from __future__ import annotations

import pyarrow.parquet as pq
import pytest

from schemas.errors import InputError, SchemaVersionError
from stages.localize.poses_io import poses_metadata, read_poses, write_poses
from tests.evaluate.poses_fixtures import HAND_MADE, make_table


def _chunk(path, column: str) -> tuple[int, int]:
    """(first byte, length) of ``column``'s column chunk in row group 0 (page headers and values)."""
    meta = pq.ParquetFile(path).metadata
    i = meta.schema.to_arrow_schema().get_field_index(column)
    col = meta.row_group(0).column(i)
    start = col.dictionary_page_offset or col.data_page_offset
    return start, col.total_compressed_size


@pytest.mark.parametrize("column", ["gt_x", "topk_scores"])
def test_no_flipped_bit_of_a_column_chunk_reads_as_other_values(tmp_path, column):
    path = tmp_path / "poses.parquet"
    write_poses(make_table(HAND_MADE, map_keyframes=150), path)
    good, want = path.read_bytes(), read_poses(path).to_pydict()
    start, size = _chunk(path, column)
    bad = tmp_path / "bad.parquet"
    refused = 0
    for at in range(start, start + size):
        data = bytearray(good)
        data[at] ^= 0x01
        bad.write_bytes(bytes(data))
        try:
            got = read_poses(bad).to_pydict()
        except InputError as exc:
            assert str(exc).startswith(f"{bad}: "), exc
            refused += 1
            continue
        assert got == want, at - start  # a flip in a page header field nobody reads (statistics) may pass
    assert refused > size // 3


def test_a_flipped_value_is_one_line_for_evaluate_and_export(tmp_path, run_cli):
    path = tmp_path / "poses.parquet"
    write_poses(make_table(HAND_MADE, map_keyframes=150), path)
    start, size = _chunk(path, "gt_x")
    data = bytearray(path.read_bytes())
    data[start + size - 2] ^= 0x01  # in the last page's values
    path.write_bytes(bytes(data))
    for args in (("evaluate", path, "--out", tmp_path / "ev"), ("export", path, "--tum", tmp_path / "p.tum")):
        code, out, err = run_cli(*args)
        assert code == 2 and err.count("\n") == 1, err
        assert err.startswith(f"modalink: error: {path}: not a readable Parquet file (") and "re-run `modalink localize`" in err
    assert not (tmp_path / "ev").exists() and not (tmp_path / "p.tum").exists()


def test_a_file_without_page_crcs_still_reads(tmp_path):
    path = tmp_path / "old.parquet"
    table = make_table(HAND_MADE, map_keyframes=150)  # as 1.4 wrote it: no footer seal either
    pq.write_table(table.replace_schema_metadata({**table.schema.metadata, b"modalink.schema_version": b"1.4"}), path,
                   compression="zstd")
    assert read_poses(path).num_rows == len(HAND_MADE)


def test_the_footer_is_sealed(tmp_path, run_cli):
    # Parquet has no checksum for its footer: a flipped bit there renames a column or changes the map's name
    path = tmp_path / "poses.parquet"
    write_poses(make_table(HAND_MADE, map_keyframes=150), path)
    good = path.read_bytes()
    assert read_poses(path).num_rows == len(HAND_MADE)
    footer = len(good) - 8 - int.from_bytes(good[-8:-4], "little")
    at = good.index(b"heading_error_deg", footer)  # the first copy in the footer: the one pyarrow reads
    renamed = good[:at] + b"heading_error_deh" + good[at + len(b"heading_error_deg"):]
    sealed = read_poses(path)
    edited = {**sealed.schema.metadata, b"modalink.map_version": b"v0002"}  # the seal copied over unchanged
    for damage in (lambda: path.write_bytes(renamed), lambda: pq.write_table(sealed.replace_schema_metadata(edited), path)):
        damage()
        code, _out, err = run_cli("evaluate", str(path), "--out", str(tmp_path / "ev"))
        assert code == 2 and err == (f"modalink: error: {path}: its metadata or column names do not match its "
                                     "modalink.content_sha256 (the footer is damaged or was edited); re-run "
                                     "`modalink localize`\n"), err
    assert not (tmp_path / "ev").exists()


def test_no_flipped_byte_of_the_footer_escapes_as_an_internal_error(tmp_path):
    path = tmp_path / "poses.parquet"
    write_poses(make_table(HAND_MADE, map_keyframes=150), path)
    good, want = path.read_bytes(), read_poses(path)
    footer = int.from_bytes(good[-8:-4], "little")
    bad = tmp_path / "bad.parquet"
    for at in range(len(good) - 8 - footer, len(good) - 8, 5):
        data = bytearray(good)
        data[at] ^= 0xFF
        bad.write_bytes(bytes(data))
        try:
            got = read_poses(bad)
        except (InputError, SchemaVersionError):
            continue
        # read: the same columns, values and modalink metadata (a flip in statistics or Arrow's own keys)
        assert got.equals(want) and poses_metadata(got) == poses_metadata(want), at


def test_an_evaluation_that_fails_leaves_the_previous_set_whole(tmp_path, monkeypatch):
    import errno
    import json

    import stages.evaluate.plots as plots
    from stages.evaluate.api import EvaluatePaths, evaluate

    first, second = tmp_path / "a.parquet", tmp_path / "b.parquet"
    write_poses(make_table(HAND_MADE, map_keyframes=150), first)
    write_poses(make_table(HAND_MADE[:3], map_keyframes=150), second)
    out = tmp_path / "ev"
    evaluate(EvaluatePaths(first, out))
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert sorted(before) == ["metrics.json", "recall_at_n.png", "trajectory.png"]

    def full_disk(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(plots, "plot_trajectory", full_disk)  # the last of the three fails
    with pytest.raises(OSError):
        evaluate(EvaluatePaths(second, out))
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # no new metrics beside old plots, no temps
    monkeypatch.undo()
    evaluate(EvaluatePaths(second, out))
    assert json.loads((out / "metrics.json").read_text())["protocols"] != json.loads(before["metrics.json"])["protocols"]
