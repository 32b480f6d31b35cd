"""Damaged ROS bags (bytes flipped across the file, cut at many lengths) give an InputError (naming the bag,
or the topic and stamp of a malformed message), or read: never another exception from rosbags' parsers,
which raise more than rosbags' own error classes (see stages.sources.rosbag_reader.bag_errors)."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from fixtures_logs import write_ros1_bag_drive, write_ros2_bag_drive  # noqa: E402

from pipeline.config import build_config  # noqa: E402
from schemas.errors import InputError  # noqa: E402
from stages.sources.rosbag_reader import RosbagDriveLog  # noqa: E402


def _read_all(path: Path) -> None:
    with RosbagDriveLog(path) as log:
        idx = log.index(build_config().source)
        list(log.read_images(idx.camera))
        list(log.read_clouds(idx.lidar))


def _outcome(path: Path) -> str:
    try:
        _read_all(path)
    except InputError as exc:
        assert str(exc).startswith((f"{path.name}: ", "/camera/", "/lidar/")), str(exc)
        return "error"
    return "read"


def test_every_flipped_byte_of_a_ros1_bag(tmp_path):
    good = write_ros1_bag_drive(tmp_path / "good.bag", n_frames=3).read_bytes()
    outcomes = []
    for pos in range(0, len(good), len(good) // 150):
        bad = bytearray(good)
        bad[pos] ^= 0x40
        path = tmp_path / "flipped.bag"
        path.write_bytes(bytes(bad))
        outcomes.append(_outcome(path))
    # both happen: a flip in pixel bytes still reads, one in a record header or definition does not
    assert outcomes.count("error") >= 30 and outcomes.count("read") >= 30


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_ros2_bag_cut_at_any_length(tmp_path, storage):
    good_dir = write_ros2_bag_drive(tmp_path / "good", n_frames=3, storage=storage)
    data_file = next(f for f in good_dir.iterdir() if f.suffix in (".db3", ".mcap"))
    data = data_file.read_bytes()
    outcomes = []
    for cut in range(0, len(data), max(1, len(data) // 40)):
        bad_dir = tmp_path / f"cut_{cut}"
        shutil.copytree(good_dir, bad_dir)
        (bad_dir / data_file.name).write_bytes(data[:cut])
        outcomes.append(_outcome(bad_dir))
    assert outcomes.count("error") >= 20


def test_an_mcap_message_cut_short_names_its_topic_and_time(tmp_path):
    from fixtures_logs import ODOM_TOPIC, drive_messages
    from stages.simulate.writer import McapSink
    from stages.sources.mcap_reader import McapDriveLog

    path = tmp_path / "cut.mcap"
    cut_ns = []
    with open(path, "wb") as f:
        sink = McapSink(f, compression="none")
        serialize = sink.builder.serialize
        for topic, msgtype, stamp, msg in drive_messages(ros1=False, n_frames=3):
            # the first odometry message loses its pose: its bytes end 40 bytes in
            cut = topic == ODOM_TOPIC and not cut_ns
            sink.builder.serialize = (lambda m, t: serialize(m, t)[:40]) if cut else serialize
            cut_ns += [stamp] if cut else []
            sink.write(topic, msgtype, stamp, msg)
        sink.finish()
    log = McapDriveLog(path)
    try:
        with pytest.raises(InputError, match=rf"^cut.mcap: cannot deserialise nav_msgs/msg/Odometry on /odom at log time "
                                             rf"{cut_ns[0]} ns \(SerdeError: .*\); the message or its schema is corrupt$"):
            log.index(build_config().source)
    finally:
        log.close()
