"""build-map with virtual views: one row per (keyframe, view), the view's pose, empty shares and warnings."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.config import build_config
from schemas.config import FovConfig
from schemas.errors import ConfigError
from schemas.shard import SHARD_CONTRACT, SHARD_SET_CONTRACT, KeyframeRecord
from schemas.versioning import seal
from stages.encoder.api import load_encoder
from stages.fov.transform import fov_transform, render_view
from stages.fov.views import T_world_view
from stages.index.build import build_map, open_shard_set
from stages.shards.writer import write_records
from tests.fov.view_scene import H, K, W, camera_T_cam_lidar, street_scan
from tests.index.map_fixtures import manifest_parts, tiny_model

FOV = {"out_width": 160, "out_height": 40}


def _write_drive(shards: Path, drive: str, front_only: bool = False, count: int = 3, heading_deg: float = 0.0) -> Path:
    """Keyframes 5 m apart along world x of the synthetic street, the car heading ``heading_deg`` from +x;
    ``front_only``: a LiDAR that sees ahead only."""
    scene, ego = street_scan()
    points = np.concatenate([scene, ego])
    if front_only:
        points = points[points[:, 0] > 1.0]
    T_cam_lidar = camera_T_cam_lidar()
    cfg = FovConfig(**FOV)
    recs = []
    for k in range(count):
        fov = fov_transform(np.zeros((H, W, 3), np.uint8), points, K, T_cam_lidar, cfg)
        a = np.radians(heading_deg)
        T_world_lidar = np.eye(4)
        T_world_lidar[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        T_world_lidar[0, 3] = 5.0 * k
        T_world_cam = T_world_lidar @ np.linalg.inv(T_cam_lidar)
        recs.append(KeyframeRecord(
            drive_id=drive, keyframe_index=k, frame_index=k, stamp_ns=(k + 1) * 10**9, lidar_stamp_ns=(k + 1) * 10**9,
            travelled_m=5.0 * k, T_world_cam=T_world_cam, T_world_lidar=T_world_lidar, T_cam_lidar=T_cam_lidar, K=fov.K,
            rgb=fov.rgb, depth_m=fov.depth_m, mask=fov.mask, scan_xyz=fov.scan_xyz, crop_top=fov.crop_top,
            crop_bottom=fov.crop_bottom, source_width=W, source_height=H, K_source=K, world_frame="map",
            source=f"{drive}.mcap", camera_topic="/cam", lidar_topic="/lidar"))
    folder = shards / drive
    parts = write_records(folder, recs, rows_per_part=2)
    manifest = {"parts": manifest_parts(parts), "schema": SHARD_SET_CONTRACT.name, "schema_version": str(SHARD_SET_CONTRACT), "drive_id": drive,
                "config": {"fov": {**FOV, "ego_box_m": list(cfg.ego_box_m)}}, "world_frame": "map",
                "counts": {"keyframes": count}}
    (folder / "manifest.json").write_text(json.dumps(seal(manifest)) + "\n")
    return folder


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("views")
    _write_drive(root / "shards", "d360")
    _write_drive(root / "shards", "dfront", front_only=True)
    return root, load_encoder(tiny_model(root / "m.pt"))


def _table(root: Path, name: str, version: str):
    folder = root / "maps" / name / version
    from stages.index.layout import read_rows
    from stages.index.store import read_manifest

    return read_rows(folder, read_manifest(folder)).to_pydict(), json.loads((folder / "manifest.json").read_text())


def test_every_view_is_a_row_with_its_own_pose_and_descriptor(workspace):
    root, enc = workspace
    sets = [open_shard_set("d360", root / "shards" / "d360")]
    out = build_map(sets, enc, root / "maps" / "v", map_name="v", model_name="m", view_yaws_deg=(0.0, 90.0, 180.0, 270.0))
    rows, manifest = _table(root, "v", out.version)
    assert rows["keyframe_id"] == list(range(12)) and manifest["keyframe_count"] == 12
    assert rows["keyframe_index"] == [0] * 4 + [1] * 4 + [2] * 4
    assert rows["view_yaw_deg"] == [0.0, 90.0, 180.0, 270.0] * 3 and manifest["view_yaws_deg"] == [0.0, 90.0, 180.0, 270.0]
    T = np.asarray(rows["T_world_cam"]).reshape(-1, 4, 4)
    T_cam_lidar = camera_T_cam_lidar()
    T_world_cam = np.eye(4) @ np.linalg.inv(T_cam_lidar)
    for j, yaw in enumerate((0.0, 90.0, 180.0, 270.0)):
        np.testing.assert_allclose(T[j], T_world_view(T_world_cam, T_cam_lidar, yaw), atol=1e-12)
    # Optical axes in the world: ahead (+x), left (+y), behind, right; positions the real camera's.
    np.testing.assert_allclose(T[:4, :3, 2], [[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], atol=1e-9)
    np.testing.assert_allclose(np.asarray(rows["qw"][:4]) ** 2 + np.asarray(rows["qz"][:4]) ** 2 + np.asarray(rows["qx"][:4]) ** 2
                               + np.asarray(rows["qy"][:4]) ** 2, 1.0, atol=1e-9)
    # Descriptors: view 0 encodes the stored depth image, view 180 the depth image rendered from the scan.
    from stages.shards.reader import iter_records, list_parts

    rec = next(iter(iter_records(list_parts(root / "shards" / "d360"))))
    desc = np.asarray(rows["descriptor"], np.float32)
    back, _, _ = render_view(rec.scan_xyz, rec.K, rec.T_cam_lidar, 160, 40, FovConfig(**FOV), yaw_deg=180.0)
    np.testing.assert_allclose(desc[0], enc.encode_depth(rec.depth_m[None])[0], atol=1e-5)
    np.testing.assert_allclose(desc[2], enc.encode_depth(back[None])[0], atol=1e-5)
    assert float(desc[0] @ desc[2]) < 0.999  # the back view is another image
    assert out.warnings == []


def test_view_list_is_part_of_the_fingerprint(workspace):
    root, enc = workspace
    sets = [open_shard_set("d360", root / "shards" / "d360")]
    maps = root / "maps" / "fp"
    a = build_map(sets, enc, maps, map_name="fp", model_name="m", view_yaws_deg=(0.0,))
    b = build_map(sets, enc, maps, map_name="fp", model_name="m", view_yaws_deg=(0.0, 180.0))
    c = build_map(sets, enc, maps, map_name="fp", model_name="m", view_yaws_deg=(0.0, 180.0))
    assert (a.version, b.version, c.version) == ("v0001", "v0002", "v0002") and b.created and not c.created
    assert _table(root, "fp", "v0001")[1]["keyframe_count"] == 3 and _table(root, "fp", "v0002")[1]["keyframe_count"] == 6


def test_a_lidar_that_is_not_360_is_reported(workspace):
    root, enc = workspace
    sets = [open_shard_set(d, root / "shards" / d) for d in ("d360", "dfront")]
    out = build_map(sets, enc, root / "maps" / "w", map_name="w", model_name="m", view_yaws_deg=(0.0, 180.0))
    _, manifest = _table(root, "w", out.version)
    empty = manifest["view_empty_fraction"]
    assert set(empty) == {"d360", "dfront"} and set(empty["dfront"]) == {"0", "180"}
    assert empty["dfront"]["180"] == 1.0 and empty["dfront"]["0"] == empty["d360"]["0"] < 0.6
    assert empty["d360"]["180"] < 0.6
    assert len(out.warnings) == 1
    assert out.warnings[0].startswith("drive dfront: view yaw 180 deg is 100% empty (its fullest view ")
    assert out.warnings[0].endswith("take 180 out of map.view_yaws_deg or map this drive on its own")


@pytest.mark.parametrize("value, message", [
    ("[0, 180, 180]", r"map.view_yaws_deg: yaw 180 repeats yaw 180 \(the same heading\); list each view once"),
    ("[0, -180, 180]", r"map.view_yaws_deg: yaw 180 repeats yaw -180 \(the same heading\); list each view once"),
    ("[0, 360]", r"map.view_yaws_deg: yaw 360 is out of range; give degrees in \[-180, 360\)"),
    ("[]", r"map.view_yaws_deg: give at least one view yaw"),
])
def test_bad_view_lists_are_config_errors_at_load(value, message):
    with pytest.raises(ConfigError, match=message):
        build_config("tiny", overrides=[f"map.view_yaws_deg={value}"])
    assert build_config("tiny").map.view_yaws_deg == (0.0, 180.0)
    assert build_config("tiny", overrides=["map.view_yaws_deg=[0, 90, 180, 270]"]).map.view_yaws_deg == (0.0, 90.0, 180.0, 270.0)


def test_cli_prints_the_warning_and_refuses_old_shards(workspace, tmp_path, run_cli):
    import shutil

    root, _ = workspace
    ws = tmp_path / "ws"
    shutil.copytree(root / "shards" / "dfront", ws / "shards" / "dfront")
    tiny_model(ws / "models" / "m" / "model.pt")
    code, out, err = run_cli("build-map", "--model", "m", "--name", "w", "--set", "map.view_yaws_deg=[0,180]")
    assert code == 0, err
    assert "modalink: warning: drive dfront: view yaw 180 deg is 100% empty" in err
    assert "3 keyframes x 2 views (0, 180 deg)" in out
    # A drive ingested before the full scan was kept: one line naming the drive and the fix.
    old = ws / "shards" / "dold"
    shutil.copytree(ws / "shards" / "dfront", old)
    table = pq.read_table(old / "part-00000.parquet")
    pq.write_table(table.replace_schema_metadata({b"modalink.schema": b"modalink.shard", b"modalink.schema_version": b"1.0"}),
                   old / "part-00000.parquet")
    manifest = json.loads((old / "manifest.json").read_text())
    manifest["parts"], manifest["drive_id"] = manifest_parts(sorted(old.glob("part-*.parquet"))), "dold"
    manifest["schema_version"] = "1.0"  # that ingest's set manifest: no seal
    manifest.pop("content_sha256")
    (old / "manifest.json").write_text(json.dumps(manifest) + "\n")
    code, out, err = run_cli("build-map", "--model", "m", "--name", "o", "--drives", "dold")
    assert code != 0 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert f"drive dold: shard contract 1.0 is older than {SHARD_CONTRACT}" in err
    assert f"re-ingest with modalink >= shard contract {SHARD_CONTRACT}: `modalink ingest LOG`" in err
