"""`modalink inspect` on logs where several topics fit a role: the candidates, the flag, exit 0."""
from __future__ import annotations

from pathlib import Path

from fixtures_logs import drive_messages
from stages.simulate.writer import open_sink


def _write_with_the_product_writer(path: Path, **kw) -> Path:
    """A real MCAP (ROS 2 CDR) written by modalink's own log sink (the simulator's writer)."""
    with open_sink(path) as sink:
        for topic, msgtype, log_time_ns, msg in drive_messages(n_frames=4, **kw):
            sink.write(topic, msgtype, log_time_ns, msg)
    return path


def _rows(out: str, header: str) -> dict[str, list[str]]:
    lines = out.splitlines()
    start = lines.index(header) + 3  # header, column names, dashes
    rows = {}
    for line in lines[start:]:
        if not line.startswith(("camera", "lidar", "pose")):
            break
        cells = [c for c in line.split("  ") if c.strip()]
        rows[cells[0].strip()] = [c.strip() for c in cells[1:]]
    return rows


def test_two_cameras_and_two_lidars_list_the_candidates_and_exit_0(tmp_path, run_cli):
    log = _write_with_the_product_writer(tmp_path / "stereo.mcap",
                                         camera_topics=("/cam_left/image_raw", "/cam_right/image_raw"),
                                         lidar_topics=("/velodyne_points", "/ouster/points"))
    code, out, err = run_cli("inspect", str(log))
    assert code == 0, err
    rows = _rows(out, "role candidates:")
    assert rows == {
        "camera": ["? (several fit)", "/cam_left/image_raw, /cam_right/image_raw", "--camera-topic"],
        "camera_info": ["/camera/camera_info", "/camera/camera_info", "--camera-info-topic"],
        "lidar": ["? (several fit)", "/ouster/points, /velodyne_points", "--lidar-topic"],
        "pose": ["/odom", "/odom", "--pose-topic"],
    }
    assert out.splitlines()[-1] == (
        f"several topics fit camera, lidar: choose with --camera-topic, --lidar-topic (e.g. modalink inspect {log} "
        "--camera-topic /cam_left/image_raw --lidar-topic /ouster/points); the calibration shows once each role has one topic")
    assert "calibration" not in out.replace("the calibration shows", "") and err == ""


def test_the_flags_choose_and_the_full_report_follows(tmp_path, run_cli):
    log = _write_with_the_product_writer(tmp_path / "stereo.mcap",
                                         camera_topics=("/cam_left/image_raw", "/cam_right/image_raw"),
                                         lidar_topics=("/velodyne_points", "/ouster/points"))
    code, out, err = run_cli("inspect", str(log), "--camera-topic", "/cam_right/image_raw", "--lidar-topic", "/ouster/points")
    assert code == 0, err
    rows = _rows(out, "role candidates:")
    assert rows["camera"][0] == "/cam_right/image_raw" and rows["lidar"][0] == "/ouster/points"
    assert "camera       /cam_right/image_raw (sensor_msgs/msg/Image), 4 frames" in out
    assert "lidar        /ouster/points (sensor_msgs/msg/PointCloud2), 4 scans" in out
    assert "translation [+0.0000 -0.3000 -0.5000] m" in out  # the calibration of the chosen pair


def test_one_topic_per_role_prints_no_candidates_table(tmp_path, run_cli):
    log = _write_with_the_product_writer(tmp_path / "mono.mcap")
    code, out, err = run_cli("inspect", str(log))
    assert code == 0, err
    assert "role candidates:" not in out and "camera       /camera/image_raw (sensor_msgs/msg/Image), 4 frames" in out


def test_a_wrong_flag_is_still_one_error_line(tmp_path, run_cli):
    log = _write_with_the_product_writer(tmp_path / "stereo.mcap", camera_topics=("/a/image", "/b/image"))
    code, out, err = run_cli("inspect", str(log), "--camera-topic", "/c/image")
    assert code == 2
    assert err.strip().splitlines() == [
        "modalink: error: stereo.mcap: --camera-topic /c/image is not in the log; camera candidates: /a/image, /b/image"]
