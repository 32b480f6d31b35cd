"""The path from a notebook: each stage one call, config and paths in, a typed result naming what it wrote."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
pytest.importorskip("stages.simulate.drive")

from index.map_fixtures import tiny_model  # noqa: E402

from pipeline.config import build_config  # noqa: E402
from stages.evaluate.api import EvaluatePaths, evaluate  # noqa: E402
from stages.index.api import BuildMapPaths, build_map_version  # noqa: E402
from stages.ingest.run import ingest_log  # noqa: E402
from stages.localize.api import LocalizePaths, localize  # noqa: E402
from stages.localize.poses_io import read_poses  # noqa: E402


def test_ingest_build_map_localize_evaluate_from_python(tmp_path, run_cli):
    log = tmp_path / "sim0.mcap"
    assert run_cli("simulate", "--town", "0", "--drive", "0", "--seconds", "6", "--rate", "2", "--width", "320",
                   "--height", "100", "--no-shadows", "--out", str(log))[0] == 0
    cfg = build_config("tiny", overrides=["localize.sequence_window=4"])
    ws = tmp_path / "ws"
    ing = ingest_log(log, ws / "shards" / "sim0", cfg, "sim0")
    assert ing.shard_dir == ws / "shards" / "sim0" and ing.keyframes >= 5
    model = tiny_model(ws / "models" / "m0" / "model.pt")
    built = build_map_version(cfg, BuildMapPaths((("sim0", ing.shard_dir),), model, ws / "maps" / "city"))
    assert built.created and built.version == "v0001" and built.version_dir == ws / "maps" / "city" / "v0001"
    assert built.keyframes == ing.keyframes and built.views == (0.0, 180.0)
    manifest = json.loads((built.version_dir / "manifest.json").read_text())
    assert manifest["keyframe_count"] == 2 * ing.keyframes and manifest["model_name"] == "m0"
    again = build_map_version(cfg, BuildMapPaths((("sim0", ing.shard_dir),), model, ws / "maps" / "city"))
    assert not again.created and again.version == "v0001"  # the same inputs publish nothing new
    loc = localize(cfg, LocalizePaths((log,), built.version_dir, model, tmp_path / "poses.parquet"))
    assert loc.rows == 12 and read_poses(loc.out).num_rows == 12 and loc.logs[0].window.frames == 4
    ev = evaluate(EvaluatePaths(loc.out, tmp_path / "eval"))
    assert ev.metrics["protocols"]["same-traversal"]["queries"] == 12
    assert json.loads(ev.metrics_json.read_text()) == ev.metrics
