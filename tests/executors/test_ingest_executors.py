"""Ingest through the executors: same bytes on local and Ray, failed logs reported by name, URI storage."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from fixtures_logs import write_mcap_drive
from pipeline.config import preset
from pipeline.executors import get_executor
from pipeline.executors.ingest_tasks import run_ingest
from pipeline.workspace import Workspace
from stages.io.atomic import sha256_file


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> list[tuple[Path, str]]:
    """Two tiny real MCAP drives (20 and 30 frames, 10 and 8 m/s: 4 and 5 keyframes at 5 m) + one corrupt."""
    d = tmp_path_factory.mktemp("logs")
    a = write_mcap_drive(d / "a.mcap", n_frames=20)
    b = write_mcap_drive(d / "b.mcap", n_frames=30, speed_mps=8.0)
    bad = d / "bad.mcap"
    bad.write_bytes(a.read_bytes()[: a.stat().st_size // 3])  # truncated mid-chunk
    return [(a, "a"), (b, "b"), (bad, "bad")]


def _digests(shards: Path) -> dict[str, str]:
    return {str(p.relative_to(shards)): sha256_file(p) for p in sorted(shards.rglob("*")) if p.is_file()}


def test_local_and_ray_write_byte_identical_shards(logs, tmp_path, ray_ex):
    cfg = preset("tiny")
    good = logs[:2]
    ws_local, ws_ray = Workspace(tmp_path / "local"), Workspace(tmp_path / "ray")
    res_local = run_ingest(good, ws_local.shards_dir, cfg, get_executor("local", workers=2))
    res_ray = run_ingest(good, ws_ray.shards_dir, cfg, ray_ex)
    assert [(r.name, r.ok, r.value.keyframes) for r in res_local] == [("a", True, 4), ("b", True, 5)]
    assert [(r.name, r.ok, r.value.keyframes) for r in res_ray] == [("a", True, 4), ("b", True, 5)]
    d_local, d_ray = _digests(ws_local.shards_dir), _digests(ws_ray.shards_dir)
    assert sorted(d_local) == ["a/manifest.json", "a/part-00000.parquet", "b/manifest.json", "b/part-00000.parquet"]
    assert d_local == d_ray  # parts and manifests alike
    # A finished rerun on Ray is a no-op: reported up to date, no byte changed.
    again = run_ingest(good, ws_ray.shards_dir, cfg, ray_ex)
    assert [r.value.up_to_date for r in again] == [True, True]
    assert _digests(ws_ray.shards_dir) == d_ray


@pytest.mark.parametrize("name", ["local", "ray"])
def test_failed_log_retried_then_reported_others_finish(logs, tmp_path, name, ray_ex):
    ex = ray_ex if name == "ray" else get_executor("local", workers=2)
    ws = Workspace(tmp_path / "ws")
    res = run_ingest(logs, ws.shards_dir, preset("tiny"), ex, retries=1)
    by = {r.name: r for r in res}
    assert [r.name for r in res] == ["a", "b", "bad"]  # input order
    assert by["a"].ok and by["b"].ok and by["a"].value.keyframes == 4 and by["b"].value.keyframes == 5
    assert not by["bad"].ok and by["bad"].attempts == 1  # a truncated log (InputError) is not retried
    assert by["bad"].error.startswith("bad.mcap: the MCAP file is truncated"), by["bad"].error
    # Nothing partial visible: the failed drive has no complete shard set.
    assert ws.drive_ids() == ["a", "b"]
    assert not (ws.shards_dir / "bad" / "manifest.json").exists()


def test_uri_workspace_matches_local_path(logs, tmp_path):
    cfg = preset("tiny")
    ex = get_executor("local", workers=1)
    run_ingest(logs[:1], tmp_path / "plain", cfg, ex)
    uri = (tmp_path / "remote").as_uri()  # file:///...: the pyarrow filesystem path a bucket URI takes
    res = run_ingest([(logs[0][0].as_uri(), "a")], uri, cfg, ex)
    assert res[0].ok and res[0].value.keyframes == 4 and res[0].value.shard_dir == uri + "/a"
    assert _digests(tmp_path / "remote") == _digests(tmp_path / "plain")
    manifest = json.loads((tmp_path / "remote" / "a" / "manifest.json").read_text())
    assert manifest["counts"]["keyframes"] == 4 and manifest["inputs"][0]["name"] == "a.mcap"
    again = run_ingest([(logs[0][0].as_uri(), "a")], uri, cfg, ex)
    assert again[0].value.up_to_date


def test_cli_ingest_executor_ray_and_failed_log(logs, tmp_path, run_cli, ray_ex, monkeypatch):
    a, b, bad = (str(p) for p, _ in logs)
    monkeypatch.chdir(logs[0][0].parent)  # relative log paths reach the Ray workers as absolute ones
    code, out, err = run_cli("ingest", "a.mcap", "b.mcap", "--preset", "tiny", "--executor", "ray", "--workspace", tmp_path / "r")
    assert code == 0, err
    assert "2 logs, 9 keyframes in" in out + err
    assert "a: 4 keyframes, 19.0 m" in out + err
    code, out, err = run_cli("ingest", a, bad, b, "--preset", "tiny", "--workers", "2", "--workspace", tmp_path / "l")
    assert code == 2, (out, err)
    assert f"{bad}: failed after 1 attempt(s): bad.mcap: the MCAP file is truncated" in err
    assert f"modalink: error: 1 of 3 logs failed: bad ({bad}); the other logs were ingested" in err
    assert Workspace(tmp_path / "l").drive_ids() == ["a", "b"]
    code, out, err = run_cli("ingest", bad, "--workspace", tmp_path / "one")  # one log: its own error line
    assert code == 2 and err.strip().splitlines()[-1].startswith("modalink: error: bad.mcap: the MCAP file is truncated")
    code, out, err = run_cli("ingest", a, "--ray-address", "auto", "--workspace", tmp_path / "x")
    assert code == 5 and "modalink: error: --ray-address needs --executor ray" in err
