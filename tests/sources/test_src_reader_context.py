"""The log readers (MCAP, bags, KITTI) are context managers (closed on the way out, also on an error) with typed handles."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from fixtures_logs import expected_image, write_mcap_drive, write_ros1_bag_drive, write_ros2_bag_drive  # noqa: E402

from schemas.config import SourceConfig  # noqa: E402
from stages.sources.kitti_reader import KittiFile  # noqa: E402
from stages.sources.open import open_log  # noqa: E402


def _open_files_under(folder: Path) -> int:
    """How many file descriptors of this process point into ``folder`` (Linux /proc)."""
    fds = Path("/proc/self/fd")
    return sum(1 for fd in fds.iterdir() if str(fd.resolve()).startswith(str(folder.resolve())))


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="counts open files through Linux /proc")
@pytest.mark.parametrize("kind", ["ros1", "ros2", "mcap"])
def test_a_log_reader_closes_at_the_end_of_its_block(tmp_path, kind):
    path = {"ros1": lambda: write_ros1_bag_drive(tmp_path / "d.bag", n_frames=4),
            "ros2": lambda: write_ros2_bag_drive(tmp_path / "d2", n_frames=4),
            "mcap": lambda: write_mcap_drive(tmp_path / "d.mcap", n_frames=4)}[kind]()
    with open_log(path) as log:
        idx = log.index(SourceConfig())
        (ref, rgb), = log.read_images(idx.camera[2:3])
        assert _open_files_under(tmp_path) >= 1
    assert _open_files_under(tmp_path) == 0
    if kind != "mcap":
        assert ref.handle == 2  # the handle: the message's position in its topic
    np.testing.assert_array_equal(rgb, expected_image(2))
    with pytest.raises(RuntimeError, match="inside"):
        with open_log(path) as log:
            assert _open_files_under(tmp_path) >= 1
            raise RuntimeError("inside")
    assert _open_files_under(tmp_path) == 0


def test_kitti_refs_carry_the_frame_file(kitti_drive):
    with open_log(kitti_drive) as log:
        idx = log.index(SourceConfig())
    ref = idx.camera[3]
    assert isinstance(ref.handle, KittiFile) and ref.handle.number == int(Path(ref.handle.path).stem)
    assert Path(ref.handle.path).parent == kitti_drive / "image_02" / "data"
