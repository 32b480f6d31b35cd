"""`modalink inspect --preview`: a sheet of keyframes as ingest makes them."""
from __future__ import annotations

import sys
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import fixtures_logs as fx  # noqa: E402


def test_inspect_preview_writes_a_sheet(run_cli, tmp_path):
    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=23)
    out = tmp_path / "sheet.png"
    code, stdout, err = run_cli("inspect", log, "--preview", out, "--preview-frames", "2",
                                "--set", "fov.out_width=16", "--set", "fov.out_height=8",
                                "--set", "fov.lidar_max_elevation_deg=60")
    assert code == 0, err
    assert f"preview of 2 keyframes -> {out}" in stdout
    img = cv2.imread(str(out))
    # 2 panels of 16 px + 8 px gap each; 4 rows of 8 px + 3 gaps of 4 px.
    assert img.shape == (4 * 8 + 3 * 4, 2 * (16 + 8), 3)
