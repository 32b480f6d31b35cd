"""An interrupted ingest whose leftovers were damaged before the rerun: a kept part whose bytes changed is
written again (never sealed into the new manifest), and a `.progress.json` that is not what an ingest
writes (binary, a list, edited entries) makes the rerun start over instead of failing with a traceback."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import fixtures_logs as fx  # noqa: E402

from pipeline.config import build_config  # noqa: E402
from stages.ingest.run import ingest_log  # noqa: E402
from stages.ingest.set_state import PROGRESS  # noqa: E402
from stages.ingest.swap import staging_dir  # noqa: E402
from stages.shards.verify import verify_shard_set  # noqa: E402
from tests.ingest.interrupt import interrupt_ingest  # noqa: E402

CFG = build_config("tiny", None, ["fov.out_width=16", "fov.out_height=8", "fov.lidar_max_elevation_deg=60"])


@pytest.fixture
def interrupted(tmp_path):
    """(log, clean shard folder, target folder) with the target's ingest killed after two finished parts."""
    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=31)  # 7 keyframes, parts of 2
    clean = ingest_log(log, tmp_path / "clean" / "d", CFG, "d", rows_per_part=2).shard_dir
    target = tmp_path / "resumed" / "d"
    interrupt_ingest(log, target, CFG, after_keyframes=5)
    assert sorted(p.name for p in staging_dir(target).glob("part-*")) == ["part-00000.parquet", "part-00001.parquet"]
    return log, clean, target


def _rerun_decodes(log: Path, target: Path) -> int:
    """Rerun the ingest; returns how many keyframes it decoded again."""
    seen = {"n": 0}
    res = ingest_log(log, target, CFG, "d", on_keyframe=lambda: seen.__setitem__("n", seen["n"] + 1), rows_per_part=2)
    assert res.keyframes == 7
    return seen["n"]


def _same_as_clean(clean: Path, target: Path) -> None:
    names = sorted(p.name for p in clean.glob("part-*"))
    assert names == sorted(p.name for p in target.glob("part-*"))
    for n in names:
        assert (clean / n).read_bytes() == (target / n).read_bytes(), n
    verify_shard_set(target, "d", check_sha256=True)


def test_a_kept_part_damaged_after_the_interruption_is_written_again(interrupted):
    log, clean, target = interrupted
    part = staging_dir(target) / "part-00001.parquet"
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 0xFF
    part.write_bytes(bytes(data))
    assert _rerun_decodes(log, target) == 5  # part 0 kept (intact), keyframes 2..6 decoded again
    _same_as_clean(clean, target)


@pytest.mark.parametrize("content", [
    bytes(range(128, 200)),
    b"[1, 2]",
    b'"x"',
    None,  # the real file with its entries edited: plan_end as text
], ids=["not-text", "a-list", "a-string", "edited-entry"])
def test_a_progress_file_not_written_by_ingest_means_start_over(interrupted, content):
    log, clean, target = interrupted
    progress = staging_dir(target) / PROGRESS
    if content is None:
        saved = json.loads(progress.read_text())
        saved["parts"][0]["plan_end"] = "2"
        content = json.dumps(saved).encode()
    progress.write_bytes(content)
    assert _rerun_decodes(log, target) == 7  # nothing trusted: every keyframe decoded again
    _same_as_clean(clean, target)


def test_a_progress_file_of_an_older_ingest_without_part_hashes_starts_over(interrupted):
    log, clean, target = interrupted
    progress = staging_dir(target) / PROGRESS
    saved = json.loads(progress.read_text())
    for entry in saved["parts"]:
        del entry["sha256"]
    progress.write_text(json.dumps(saved))
    assert _rerun_decodes(log, target) == 7
    _same_as_clean(clean, target)


def test_a_second_ingest_of_a_drive_being_written_is_a_workspace_problem(tmp_path, run_cli):
    # exit 6 (the README's "a concurrent writer"), not 2 (bad input data)
    import fcntl
    import os

    small = ["--preset", "tiny", "--set", "fov.out_width=16", "--set", "fov.out_height=8",
             "--set", "fov.lidar_max_elevation_deg=60"]
    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=6)
    final = tmp_path / "ws" / "shards" / "d"
    lock = staging_dir(final).with_name("d.lock")
    lock.parent.mkdir(parents=True)
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # another ingest holds the drive
    try:
        code, _out, err = run_cli("ingest", str(log), *small)
    finally:
        os.close(fd)
    assert code == 6 and err == (f"modalink: error: drive d: another ingest is writing it now ({lock}); wait for it "
                                 "to finish, then run again\n"), err
    assert run_cli("ingest", str(log), *small)[0] == 0
