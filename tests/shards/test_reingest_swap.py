"""Re-ingest never loses the old shard set: a failed or killed re-ingest leaves it byte-identical, a
finished one swaps the new set in whole; stale sets (other shard code or contract) are re-made."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import fixtures_logs as fx  # noqa: E402

from pipeline.config import build_config  # noqa: E402
from pipeline.workspace import Workspace  # noqa: E402
from schemas.errors import InputError  # noqa: E402
from stages.ingest import set_state as ingest_state  # noqa: E402  (the inputs key ingest compares)
from stages.ingest.run import ingest_log  # noqa: E402
from stages.shards.reader import read_meta  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SMALL = ["fov.out_width=16", "fov.out_height=8", "fov.lidar_max_elevation_deg=60"]
CFG = build_config("tiny", None, SMALL)


def staging_dir(final: Path) -> Path:
    return final.parent / ".staging" / final.name


def keyframes_of(folder: Path) -> int:
    """Rows of the parts the manifest lists (the complete set's keyframes)."""
    import json

    names = [p["name"] for p in json.loads((folder / "manifest.json").read_text())["parts"]]
    return read_meta([folder / n for n in names]).num_rows


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative name -> bytes)."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_failed_reingest_keeps_the_old_set_byte_identical(tmp_path):
    good = fx.write_mcap_drive(tmp_path / "good.mcap", n_frames=23)
    shard_dir = tmp_path / "ws" / "shards" / "d"
    ingest_log(good, shard_dir, CFG, "d")
    before = snapshot(shard_dir)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(InputError, match="truncated.mcap"):
        ingest_log(truncated, shard_dir, CFG, "d")
    assert snapshot(shard_dir) == before
    assert Workspace(tmp_path / "ws").drive_ids() == ["d"]
    # A re-ingest interrupted mid-way (here by an exception from the progress hook) keeps it too.
    n = {"k": 0}

    def stop_at_third() -> None:
        n["k"] += 1
        if n["k"] == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ingest_log(good, shard_dir, build_config("tiny", None, SMALL + ["keyframes.spacing_m=2"]), "d",
                   on_keyframe=stop_at_third, rows_per_part=1)
    assert snapshot(shard_dir) == before
    assert len(list(staging_dir(shard_dir).glob("part-*"))) == 2  # kept for a resume, invisible to readers


def test_finished_reingest_swaps_the_whole_new_set_in(tmp_path):
    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=23)
    shard_dir = tmp_path / "shards" / "d"
    assert ingest_log(log, shard_dir, CFG, "d").keyframes == 5
    res = ingest_log(log, shard_dir, build_config("tiny", None, SMALL + ["keyframes.spacing_m=2"]), "d")
    assert res.keyframes == 12 and res.remade_reason == "the config changed (keyframes)"
    assert sorted(p.name for p in shard_dir.iterdir()) == ["manifest.json", "part-00000.parquet"]
    assert keyframes_of(shard_dir) == 12
    assert not (tmp_path / "shards" / ".staging").exists()  # nothing left beside the set


def test_two_step_swap_fallback_restores_the_old_set_after_a_kill(tmp_path):
    from stages.ingest.swap import recover_interrupted_swap, swap_in

    final = tmp_path / "shards" / "d"
    final.mkdir(parents=True)
    (final / "manifest.json").write_text("old")
    aside = staging_dir(final).with_name("d.old")
    aside.parent.mkdir(parents=True)
    os.rename(final, aside)  # what a kill between the fallback's two renames leaves
    recover_interrupted_swap(final)
    assert (final / "manifest.json").read_text() == "old" and not aside.exists()
    staged = staging_dir(final)
    staged.mkdir()
    (staged / "manifest.json").write_text("new")
    swap_in(staged, final)
    assert (final / "manifest.json").read_text() == "new" and not staged.exists()


def test_set_of_older_shard_code_is_remade_with_a_line(run_cli, tmp_path, monkeypatch):
    log = fx.write_mcap_drive(tmp_path / "town.mcap", n_frames=12)
    opts = [a for s in SMALL for a in ("--set", s)]
    assert run_cli("ingest", log, *opts)[0] == 0
    monkeypatch.setattr(ingest_state, "SHARD_CODE_VERSION", ingest_state.SHARD_CODE_VERSION + 1)
    code, out, err = run_cli("ingest", log, *opts)
    v = ingest_state.SHARD_CODE_VERSION
    assert code == 0 and f"town: shard set re-made: it was made by shard code version {v - 1}, this version is {v}" in out
    code, out, _ = run_cli("ingest", log, *opts)
    assert code == 0 and out.startswith("town: up to date")
    made_with = str(ingest_state.SHARD_CONTRACT)
    monkeypatch.setattr(ingest_state, "SHARD_CONTRACT", type(ingest_state.SHARD_CONTRACT)("modalink.shard", 99, 0))
    code, out, _ = run_cli("ingest", log, *opts)
    assert code == 0 and f"town: shard set re-made: it has shard contract {made_with}, this version writes 99.0" in out


@pytest.mark.slow
def test_kill9_at_20_random_points_of_a_reingest_leaves_the_old_set(tmp_path):
    """kill -9 of `modalink ingest` (a real subprocess) at 20 random moments of its write phase."""
    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=120)
    ws = tmp_path / "ws"
    shard_dir = ws / "shards" / "d"
    opts = [a for s in SMALL for a in ("--set", s)]
    base = [sys.executable, "-m", "pipeline.cli", "ingest", str(log), "-w", str(ws), "--drive-id", "d", *opts]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    ingest_log(log, shard_dir, CFG, "d")
    old = snapshot(shard_dir)
    staged = staging_dir(shard_dir)

    def start() -> tuple[subprocess.Popen, float]:
        proc = subprocess.Popen(base + ["--spacing-m", "1"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        while proc.poll() is None and not staged.exists():
            time.sleep(0.002)
        return proc, time.perf_counter()

    proc, t0 = start()  # one full run (then restored) measures the write phase
    proc.wait(timeout=120)
    write_s = time.perf_counter() - t0
    assert proc.returncode == 0 and keyframes_of(shard_dir) == 120
    rng = random.Random(13)
    killed_running = identical = 0
    for _ in range(20):
        ingest_log(log, shard_dir, CFG, "d")  # the old set again (5 m spacing)
        assert snapshot(shard_dir) == old
        proc, t0 = start()
        time.sleep(rng.uniform(0.0, 0.9 * write_s))
        running = proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        killed_running += running
        now = snapshot(shard_dir)
        if now != old:  # only a run that got through its swap may change the set: then it is complete
            assert keyframes_of(shard_dir) == 120
        else:
            assert Workspace(ws).drive_ids() == ["d"]
            identical += 1
    print(f"kill -9 trials: 20, killed while writing: {killed_running}, old set byte-identical: {identical}, "
          f"new set complete (killed after its swap): {20 - identical}, write phase {write_s:.2f} s")
    assert killed_running >= 15  # the kills landed while the re-ingest was writing


def test_set_made_before_versions_were_recorded_is_remade(tmp_path):
    import json

    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=12)
    shard_dir = tmp_path / "shards" / "d"
    ingest_log(log, shard_dir, CFG, "d")
    m = json.loads((shard_dir / "manifest.json").read_text())
    for k in ("shard_contract", "code_version"):
        del m["inputs_key"][k]  # what an older modalink wrote
    (shard_dir / "manifest.json").write_text(json.dumps(m))
    res = ingest_log(log, shard_dir, CFG, "d")
    assert not res.up_to_date
    assert res.remade_reason == f"it was made by shard code version 1, this version is {ingest_state.SHARD_CODE_VERSION}"


def test_set_with_an_edited_manifest_is_refused_then_remade(tmp_path):
    import json

    from stages.shards.verify import verify_shard_set

    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=23)
    shard_dir = tmp_path / "ws" / "shards" / "d"
    first = ingest_log(log, shard_dir, CFG, "d")
    manifest = json.loads((shard_dir / "manifest.json").read_text())
    assert manifest["schema_version"] == "1.1" and len(manifest["content_sha256"]) == 64
    manifest["drive_length_m"] += 100.0
    (shard_dir / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    with pytest.raises(InputError, match=r"shards/d/manifest\.json: its content does not match its content_sha256 \(the "
                                         r"file was edited after it was written\); re-ingest the drive: "
                                         r"`modalink ingest LOG --drive-id d`"):
        verify_shard_set(shard_dir, "d")
    again = ingest_log(log, shard_dir, CFG, "d")  # the remedy the line names
    assert not again.up_to_date and "does not match its content_sha256" in again.remade_reason
    assert again.keyframes == first.keyframes and verify_shard_set(shard_dir, "d").manifest == first.manifest
