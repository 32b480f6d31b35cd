"""Bad KITTI raw folders (synthetic, written here; one on a copy of the real drive): one clear refusal each,
never a silent wrong pairing or an internal error."""
from __future__ import annotations

import re
import shutil

import pytest

from schemas.errors import CalibrationError, InputError
from stages.sources.kitti_reader import parse_timestamps
from stages.sources.open import open_log
from tests.kitti_folder import CAM_TO_CAM, IMU_TO_VELO, VELO_TO_CAM, stamp_line, write_calib, write_drive, write_frame


def _numbers(refs) -> list[int]:
    return [r.handle.number for r in refs]


def test_frames_pair_by_number_in_a_full_drive_and_a_reduced_copy(tmp_path):
    for frames in (range(6), range(0, 12, 2)):
        drive = write_drive(tmp_path / str(len(frames) * frames.step), frames=frames)
        idx = open_log(drive).index(None)
        assert _numbers(idx.camera) == _numbers(idx.lidar) == list(frames)
        cam = parse_timestamps(drive / "image_02" / "timestamps.txt")
        lid = parse_timestamps(drive / "velodyne_points" / "timestamps.txt")
        assert [r.stamp_ns for r in idx.camera] == cam.tolist() and [r.stamp_ns for r in idx.lidar] == lid.tolist()
        # the image and the scan of one frame number are 4 ms apart: the same frame
        assert {c.stamp_ns - s.stamp_ns for c, s in zip(idx.camera, idx.lidar)} == {4_000_000}
        assert idx.poses.stamps_ns.size == len(frames)


def test_image_gap_with_an_extra_frame_is_refused_not_shifted(tmp_path):
    drive = write_drive(tmp_path, frames=range(10))
    data = drive / "image_02" / "data"
    (data / "0000000004.png").unlink()
    (data / "0000000005.png").unlink()
    write_frame(data / "0000000010.png", 10)
    write_frame(data / "0000000011.png", 11)
    with pytest.raises(InputError, match=r"^\S+2011_09_26_drive_0001_sync: image_02 and velodyne_points hold different "
                                         r"frames: frame\(s\) 10, 11 \(2 in all\) only in image_02/data; frame\(s\) 4, 5 "
                                         r"\(2 in all\) only in velodyne_points/data; a synced KITTI drive has each frame "
                                         r"in every sensor folder \(frames are paired by number\): restore or remove "
                                         r"files so the frame numbers match$"):
        open_log(drive).index(None)


def test_oxts_frames_are_checked_in_a_camera_only_read(tmp_path):
    drive = write_drive(tmp_path, frames=range(8))
    (drive / "oxts" / "data" / "0000000003.txt").rename(drive / "oxts" / "data" / "0000000008.txt")
    with pytest.raises(InputError, match=r"image_02 and oxts hold different frames: frame\(s\) 3 \(1 in all\) only in "
                                         r"image_02/data; frame\(s\) 8 \(1 in all\) only in oxts/data;"):
        open_log(drive).index(None, need_lidar=False)


def test_an_extract_drive_numbers_each_sensor_on_its_own(tmp_path):
    drive = write_drive(tmp_path, frames=range(6), name="2011_09_26_drive_0001_extract")
    shutil.rmtree(drive / "oxts")
    (drive / "oxts" / "data").mkdir(parents=True)
    (drive / "oxts" / "timestamps.txt").write_text("".join(stamp_line(k / 10, 0.0) for k in range(51)))
    for k in range(51):
        write_frame(drive / "oxts" / "data" / f"{k:010d}.txt", k / 10)
    idx = open_log(drive).index(None)
    assert _numbers(idx.camera) == _numbers(idx.lidar) == list(range(6)) and idx.poses.stamps_ns.size == 51


@pytest.mark.parametrize("frames, lines, detail", [
    (list(range(7)) + [8], range(9), r": no file for frame\(s\) 7 \(1 in all\)"),
    (range(10), range(9), r": frame\(s\) 9 \(1 in all\) have no timestamp line"),
    ([0, 2, 4, 6], [0, 2, 4], ""),
])
def test_files_without_a_stamp_line_or_lines_without_a_file(tmp_path, frames, lines, detail):
    drive = write_drive(tmp_path, frames=frames, lines=lines)
    n, m = len(list(frames)), len(list(lines))
    with pytest.raises(InputError, match=rf"image_02: {n} data file\(s\) but {m} timestamp line\(s\){detail}; KITTI "
                                         r"numbers frames by their timestamps.txt line \(a copy that keeps some frames "
                                         r"keeps one line per kept file, in order\): restore the missing files or lines$"):
        open_log(drive).index(None)


def test_a_file_not_named_by_frame_number(tmp_path):
    drive = write_drive(tmp_path, frames=range(3))
    write_frame(drive / "velodyne_points" / "data" / "0000000002 (copy).bin", 2)
    with pytest.raises(InputError, match=r"0000000002 \(copy\).bin: not a KITTI frame file; KITTI names each data file "
                                         r"by its frame number \(e.g. 0000000042.bin\): rename or remove it$"):
        open_log(drive).index(None)
    (drive / "velodyne_points" / "data" / "0000000002 (copy).bin").rename(drive / "velodyne_points" / "data" / "2.bin")
    with pytest.raises(InputError, match=r"velodyne_points/data: (0000000002.bin and 2.bin|2.bin and 0000000002.bin) "
                                         r"are both frame 2; keep one of them$"):
        open_log(drive).index(None)


def test_real_drive_with_a_gap_and_an_extra_image_is_refused(tmp_path, kitti_drive):
    date = tmp_path / "2011_09_26"
    shutil.copytree(kitti_drive.parent, date, ignore=shutil.ignore_patterns("*.bin", "*.png"))
    drive = date / kitti_drive.name
    for sub, ext in (("image_02", "png"), ("velodyne_points", "bin")):
        for f in (kitti_drive / sub / "data").glob(f"*.{ext}"):
            write_frame(drive / sub / "data" / f.name, int(f.stem))  # the index reads names, not pixels
    data = drive / "image_02" / "data"
    (data / "0000000072.png").unlink()
    shutil.copy(data / "0000000142.png", data / "0000000144.png")
    with pytest.raises(InputError, match=r"image_02 and velodyne_points hold different frames: frame\(s\) 144 \(1 in "
                                         r"all\) only in image_02/data; frame\(s\) 72 \(1 in all\) only in "
                                         r"velodyne_points/data;"):
        open_log(drive).index(None)


def _cut_oxts(drive, frame: int, text: str):
    path = drive / "oxts" / "data" / f"{frame:010d}.txt"
    path.write_text(text)
    return path


@pytest.mark.parametrize("keep", [0, 10, 29])
def test_an_oxts_record_of_other_than_30_values_is_refused(tmp_path, keep):
    drive = write_drive(tmp_path, frames=range(4))
    values = (drive / "oxts" / "data" / "0000000002.txt").read_text().split()
    _cut_oxts(drive, 2, " ".join(values[:keep]) + "\n")
    with pytest.raises(InputError, match=rf"oxts/data/0000000002.txt: oxts record has {keep} values, expected 30; "
                                         r"restore the file from the KITTI download \(one line of 30 numbers, see "
                                         r"oxts/dataformat.txt\)$"):
        open_log(drive).index(None)


@pytest.mark.parametrize("field, token, why", [(0, "abc", "not a number"), (5, "nan", "the pose needs finite"),
                                               (26, "8x", "not a number")])
def test_an_oxts_value_that_is_no_number_names_line_and_field(tmp_path, field, token, why):
    from stages.sources.kitti_reader import OXTS_FIELDS

    drive = write_drive(tmp_path, frames=range(4))
    values = (drive / "oxts" / "data" / "0000000001.txt").read_text().split()
    values[field] = token
    _cut_oxts(drive, 1, " ".join(values) + "\n")
    with pytest.raises(InputError, match=rf"oxts/data/0000000001.txt: line 1, value {field + 1} \({OXTS_FIELDS[field]}\) "
                                         rf"is '{token}'[,;] {why}"):
        open_log(drive).index(None)


def test_bad_oxts_exits_2_in_inspect_and_ingest(tmp_path, run_cli):
    drive = write_drive(tmp_path, frames=range(4))
    _cut_oxts(drive, 3, "abc " + " ".join(["0.5"] * 29))
    for cmd in ("inspect", "ingest"):
        code, _out, err = run_cli(cmd, drive)
        assert code == 2, err
        assert err.strip().splitlines()[-1].endswith("oxts/data/0000000003.txt: line 1, value 1 (lat) is 'abc', not a "
                                                     "number; restore the file from the KITTI download (one line of 30 "
                                                     "numbers, see oxts/dataformat.txt)")


def test_a_duplicate_oxts_stamp_drops_that_record(tmp_path):
    drive = write_drive(tmp_path, frames=range(5))
    ts = drive / "oxts" / "timestamps.txt"
    lines = ts.read_text().splitlines()
    ts.write_text("\n".join(lines[:3] + [lines[2]] + lines[4:]) + "\n")
    idx = open_log(drive).index(None)
    kept = parse_timestamps(ts)[[0, 1, 2, 4]]
    assert idx.poses.stamps_ns.tolist() == kept.tolist() and idx.poses.T_world_body.shape == (4, 4, 4)
    assert idx.skipped == {"pose_duplicate_stamp": 1}


CALIB_FIX = r"restore the file from KITTI's calibration download for this date$"
BAD_CALIB = [
    ("calib_cam_to_cam.txt", CAM_TO_CAM, "P_rect_02", "0 0 0 0 0 0 0 0 0 0 1 0",
     r"P_rect_02 has no usable intrinsics \(fx 0, fy 0, condition number of its 3x3 part inf; need fx, fy > 0 and an "
     r"invertible matrix\); "),
    ("calib_cam_to_cam.txt", CAM_TO_CAM, "P_rect_02", "700 0 600 0 0 700 180 0 700 0 600 0",
     r"P_rect_02 has no usable intrinsics \(fx 700, fy 700, condition number of its 3x3 part inf; need fx, fy > 0 "
     r"and an invertible matrix\); "),
    ("calib_cam_to_cam.txt", CAM_TO_CAM, "P_rect_02", "700 0 600 nan 0 700 180 0 0 0 1 0",
     r"P_rect_02 holds NaN or infinite values; "),
    ("calib_cam_to_cam.txt", CAM_TO_CAM, "R_rect_00", "1 0 0 0 1 0 0 0 0",
     r"R_rect_00 is not a rotation matrix \(max \|R·Rᵀ - I\| 1, determinant 0\); "),
    ("calib_cam_to_cam.txt", CAM_TO_CAM, "R_rect_00", "1 0 0 0 inf 0 0 0 1", r"R_rect_00 holds NaN or infinite values; "),
    ("calib_cam_to_cam.txt", CAM_TO_CAM, "S_rect_02", "1242", r"S_rect_02 has 1 values, need 2; "),
    ("calib_velo_to_cam.txt", VELO_TO_CAM, "R", "0 0 0 0 0 0 0 0 0",
     r"R is not a rotation matrix \(max \|R·Rᵀ - I\| 1, determinant 0\); "),
    ("calib_velo_to_cam.txt", VELO_TO_CAM, "T", "0 0 abc", r"T not numeric; need 3 numbers; "),
    ("calib_imu_to_velo.txt", IMU_TO_VELO, "R", "1 0 0 0 1 0 0 0 -1",
     r"R is not a rotation matrix \(max \|R·Rᵀ - I\| 0, determinant -1\); "),
    ("calib_imu_to_velo.txt", IMU_TO_VELO, "R", "nan 0 0 0 1 0 0 0 1", r"R holds NaN or infinite values; "),
    ("calib_imu_to_velo.txt", IMU_TO_VELO, "T", None, r"T missing; need 3 numbers; "),
]


@pytest.mark.parametrize("need_lidar", [True, False])
@pytest.mark.parametrize("name, entries, key, value, why", BAD_CALIB)
def test_unusable_calibration_entries_name_file_and_key(tmp_path, name, entries, key, value, why, need_lidar):
    drive = write_drive(tmp_path, frames=range(3))
    bad = {k: v for k, v in entries.items() if k != key or value is not None}
    if value is not None:
        bad[key] = value
    write_calib(drive.parent / name, bad)
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(drive.parent / name))}: {why}{CALIB_FIX}"):
        open_log(drive).index(None, need_lidar=need_lidar)


def test_singular_projection_exits_3_in_inspect_ingest_and_localize(tmp_path, run_cli):
    from tests.index.map_fixtures import workspace_of_drives

    ws = workspace_of_drives(tmp_path / "ws", {"d0": list(range(6))})
    assert run_cli("build-map", "--drives", "d0", "--model", "m0")[0] == 0
    drive = write_drive(tmp_path, frames=range(3))
    write_calib(drive.parent / "calib_cam_to_cam.txt", {**CAM_TO_CAM, "P_rect_02": "0 0 0 0 0 0 0 0 0 0 1 0"})
    for cmd in (["inspect"], ["ingest"], ["localize", "--out", ws / "poses.parquet"]):
        code, _out, err = run_cli(cmd[0], drive, *cmd[1:])
        assert code == 3, err
        assert err.strip().splitlines()[-1].startswith(f"modalink: error: {drive.parent}/calib_cam_to_cam.txt: "
                                                       "P_rect_02 has no usable intrinsics (fx 0, fy 0,")


@pytest.mark.parametrize("gone", [("calib_cam_to_cam.txt",), ("calib_velo_to_cam.txt", "calib_imu_to_velo.txt")])
def test_a_missing_calib_file_is_named_alone_with_the_date_folder(tmp_path, gone):
    drive = write_drive(tmp_path, frames=range(3))
    for name in gone:
        (drive.parent / name).unlink()
    it = "it" if len(gone) == 1 else "them"
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(drive.parent))}: KITTI calibration file\(s\) missing: "
                                               rf"{', '.join(gone)}; put {it} in this date folder, next to "
                                               r"2011_09_26_drive_0001_sync/ \(KITTI ships the calib_\*.txt files in "
                                               r"each date's <date>_calib.zip\)$"):
        open_log(drive).index(None)


def test_calib_files_in_the_drive_folder_are_read_too(tmp_path):
    drive = write_drive(tmp_path, frames=range(3))
    (drive.parent / "calib_cam_to_cam.txt").rename(drive / "calib_cam_to_cam.txt")
    idx = open_log(drive).index(None)
    assert idx.camera_calibration.K[0, 0] == pytest.approx(721.5377) and idx.camera_calibration.width == 1242
