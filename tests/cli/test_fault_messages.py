"""User-facing lines for faults: an empty LiDAR topic, a path given as a map name, a missing model file, a
frame that does not decode, a broken map version in `maps list`; one PID-aware temp cleaner."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import fixtures_logs as fx  # noqa: E402
from index.map_fixtures import tiny_model, write_drive  # noqa: E402

from pipeline.commands.build_map import resolve_model  # noqa: E402
from pipeline.workspace import Workspace  # noqa: E402
from schemas.errors import InputError  # noqa: E402
from stages.index.build import build_map, open_shard_set  # noqa: E402
from stages.index.store import remove_dead_temps  # noqa: E402
from stages.io.atomic import TMP_PREFIX, remove_stale_temps  # noqa: E402

SMALL = ["--set", "fov.out_width=16", "--set", "fov.out_height=8", "--set", "fov.lidar_max_elevation_deg=60"]


def _mcap_with_empty_lidar_channel(path: Path) -> Path:
    from mcap.writer import Writer

    store = fx.store_for(False)
    msgs = fx.drive_messages(n_frames=8, lidar_topics=())
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="modalink-tests")
        schemas, channels = {}, {}
        for msgtype, topic in [("sensor_msgs/msg/PointCloud2", "/lidar/points")] + [(m[1], m[0]) for m in msgs]:
            if msgtype not in schemas:
                text = store.generate_msgdef(msgtype, ros_version=2)[0]
                schemas[msgtype] = w.register_schema(name=msgtype, encoding="ros2msg", data=text.encode())
            if topic not in channels:
                channels[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=schemas[msgtype])
        for topic, msgtype, stamp, msg in msgs:
            w.add_message(channel_id=channels[topic], log_time=stamp, publish_time=stamp,
                          data=bytes(store.serialize_cdr(msg, msgtype)))
        w.finish()
    return path


def test_empty_lidar_topic_is_named_as_empty(run_cli, tmp_path):
    log = _mcap_with_empty_lidar_channel(tmp_path / "nolidar.mcap")
    code, _, err = run_cli("ingest", log, *SMALL)
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("modalink: error: nolidar.mcap: no lidar messages: /lidar/points (sensor_msgs/PointCloud2) "
                          "has none; record the lidar or pass another topic with --lidar-topic; topics with messages: ")
    assert "/lidar/points (" not in err.split("topics with messages: ")[1]


def test_map_reference_that_is_a_path(run_cli, tmp_path):
    log = fx.write_mcap_drive(tmp_path / "q.mcap", n_frames=8)
    (tmp_path / "ws" / "maps").mkdir(parents=True)
    code, _, err = run_cli("localize", log, "--map", "../x", "--out", tmp_path / "p.parquet")
    assert code == 5 and err.count("\n") == 1
    assert err == ("modalink: error: --map '../x': '../x' is not a map name (letters, digits, '.', '_', '-'; no paths); "
                   "see `modalink maps list`\n")


def test_missing_model_file_is_not_found_not_an_invalid_name(run_cli, tmp_path):
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(InputError, match=r"^/missing/file.pt: model file not found; give an existing model.pt or a "
                                         r"model name \(have: none\)$"):
        resolve_model(ws, "/missing/file.pt")
    write_drive(ws.shards_dir, "d", list(range(4)))
    code, _, err = run_cli("build-map", "--model", "/missing/file.pt")
    assert code == 2 and err == ("modalink: error: /missing/file.pt: model file not found; give an existing model.pt "
                                 "or a model name (have: none)\n")


def test_frame_decode_error_of_a_single_log_names_the_file(run_cli, tmp_path):
    log = fx.write_messages_mcap(tmp_path / "badimg.mcap", fx.drive_messages(n_frames=12, encoding="yuv9"))
    code, _, err = run_cli("ingest", log, *SMALL)
    assert code == 2 and err.count("\n") == 1
    assert err.startswith(f"modalink: error: {log.resolve()}: /camera/image_raw at ")
    assert "unsupported image encoding 'yuv9'" in err
    # inspect reads one image as ingest does: the same line, after the roles and the calibration
    code, out, err = run_cli("inspect", log)
    assert code == 2 and err.count("\n") == 1 and "roles:" in out and "K =" in out
    assert err.startswith(f"modalink: error: {log}: /camera/image_raw at ") and "unsupported image encoding 'yuv9'" in err


def test_temp_cleaner_keeps_live_writers_files_in_shard_and_map_folders(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    try:
        for folder, clean in ((tmp_path / "shards" / "d", remove_stale_temps), (tmp_path / "maps" / "m", remove_dead_temps)):
            folder.mkdir(parents=True)
            live_f = folder / f"{TMP_PREFIX}part-00000.parquet.{sleeper.pid}.abc123"
            dead_f = folder / f"{TMP_PREFIX}part-00001.parquet.{dead.pid}.def456"
            live_d = folder / f"{TMP_PREFIX}v0002.{sleeper.pid}.xyz"
            dead_d = folder / f"{TMP_PREFIX}v0003.{dead.pid}.uvw"
            old_style = folder / f"{TMP_PREFIX}manifest.json.k2j4h1"  # no pid: an older writer's, removed
            for p in (live_f, dead_f, old_style):
                p.write_text("partial")
            live_d.mkdir()
            dead_d.mkdir()
            assert clean(folder) == 3
            assert sorted(p.name for p in folder.iterdir()) == sorted([live_f.name, live_d.name])
        from stages.io.atomic import temp_prefix

        assert temp_prefix("part-00000.parquet") == f"{TMP_PREFIX}part-00000.parquet.{os.getpid()}."
    finally:
        sleeper.kill()
        sleeper.wait()


def test_maps_list_shows_a_broken_version_and_lists_the_rest(run_cli, tmp_path):
    from stages.encoder.api import load_encoder

    ws = tmp_path / "ws"
    write_drive(ws / "shards", "d", list(range(6)))
    model = tiny_model(ws / "models" / "m" / "model.pt")
    maps = ws / "maps" / "k"
    build_map([open_shard_set("d", ws / "shards" / "d")], load_encoder(model), maps, map_name="k", model_name="m")
    shutil.copytree(maps / "v0001", maps / "v0002")
    (maps / "v0002" / "manifest.json").write_text("{ not json")
    code, out, err = run_cli("maps", "list")
    assert code == 0, err
    lines = out.splitlines()
    assert lines[2].split()[:4] == ["k", "v0001", "*", "6"]
    assert lines[3].split()[:3] == ["k", "v0002", "broken"] and "not valid JSON" in lines[3]
    (maps / "CURRENT").write_text("v0009\n")  # CURRENT names a version that is not there
    m = json.loads((maps / "v0001" / "manifest.json").read_text())
    code, out, err = run_cli("maps", "list")
    assert code == 0 and "names v0009, which is not a complete version" in err and err.count("\n") == 1
    assert out.splitlines()[2].split()[:3] == ["k", "v0001", str(m["keyframe_count"])]


def test_a_refused_write_is_one_line_naming_the_final_file(monkeypatch, capsys):
    import errno

    import pipeline.cli as cli_mod

    def refuse(*_a, **_k):
        raise OSError(errno.EROFS, "Read-only file system", "/mnt/ro/.tmp-poses.parquet.4242.x1y2z3")

    monkeypatch.setattr(cli_mod.cli, "main", refuse)
    assert cli_mod.main(["localize", "x.mcap"]) == 74
    assert capsys.readouterr().err == ("modalink: error: /mnt/ro/poses.parquet: Read-only file system; the file "
                                       "system is read-only; write somewhere else\n")

    def bug(*_a, **_k):
        raise OSError(errno.ENOENT, "No such file or directory", "/x")

    monkeypatch.setattr(cli_mod.cli, "main", bug)
    assert cli_mod.main(["localize", "x.mcap"]) == 70  # not a refusal of the machine: still reported as a bug


def test_an_output_folder_under_a_file_is_one_line(run_cli, tmp_path):
    from tests.evaluate.poses_fixtures import HAND_MADE, make_table
    from stages.localize.poses_io import write_poses

    poses = tmp_path / "p.parquet"
    write_poses(make_table(HAND_MADE, map_keyframes=100), poses)
    (tmp_path / "afile").write_text("x")
    code, out, err = run_cli("evaluate", str(poses), "--out", str(tmp_path / "afile" / "ev"))
    assert code == 74, err
    assert err.strip().splitlines() == [f"modalink: error: {tmp_path / 'afile' / 'ev'}: Not a directory; a part of "
                                        "the path is a file, not a folder"]


def test_writers_that_raise_without_a_path_are_named_by_the_file_or_version_written(tmp_path, run_cli):
    import errno

    from stages.index.store import publish_version
    from stages.io.atomic import atomic_path

    # pyarrow and matplotlib raise "[Errno 28] ... No space left on device" with no filename
    with pytest.raises(OSError) as caught, atomic_path(tmp_path / "poses.parquet") as tmp:
        tmp.write_bytes(b"half")
        raise OSError(errno.ENOSPC, "Error writing bytes to file")
    assert (caught.value.errno, caught.value.filename) == (errno.ENOSPC, str(tmp_path / "poses.parquet"))
    assert not list(tmp_path.iterdir())  # nothing partial left

    def write(_tmp, _name):
        raise OSError(errno.ENOSPC, "Error writing bytes to file")

    with pytest.raises(OSError) as caught:
        publish_version(tmp_path / "maps" / "k", {"inputs": 1}, write, parent=None)
    assert caught.value.filename == str(tmp_path / "maps" / "k" / "v0001")
    assert [p.name for p in (tmp_path / "maps" / "k").iterdir() if not p.name.startswith(".")] == []
    # a CURRENT that is a symbolic link to itself
    ws = tmp_path / "ws"
    write_drive(ws / "shards", "d", list(range(6)))
    model = tiny_model(ws / "models" / "m" / "model.pt")
    from stages.encoder.api import load_encoder

    build_map([open_shard_set("d", ws / "shards" / "d")], load_encoder(model), ws / "maps" / "k", map_name="k",
              model_name="m")
    current = ws / "maps" / "k" / "CURRENT"
    current.unlink()
    current.symlink_to("CURRENT")
    line = (f"{current}: a symbolic link that points back at itself, not a file naming the version; rebuild the "
            "map: `modalink build-map --name k --drives d --rebuild`")
    assert run_cli("maps", "show", "k")[::2] == (2, f"modalink: error: {line}\n")
    assert run_cli("maps", "list")[::2] == (0, f"modalink: warning: map k: {line}\n")  # named, not left out
    current.unlink()
    current.mkdir()
    assert run_cli("maps", "show", "k")[::2] == (2, f"modalink: error: {line.replace('a symbolic link that points back at itself', 'a folder')}\n")


def test_a_config_file_that_is_not_text_is_one_line(tmp_path, run_cli):
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"PK\x03\x04\x14\x00\x00\x00\x08\x00\x9c\xff\xfe")
    code, _out, err = run_cli("train", "--config", str(bad), "--epochs", "1")
    assert code == 5 and err == (f"modalink: error: {bad}: invalid TOML (not UTF-8 text: byte 10); give a TOML config "
                                 "file or pass --set overrides instead\n")


def test_a_checkpoint_that_cannot_be_written_whole_is_an_os_refusal_naming_it(tmp_path):
    # torch's zip writer reports a short write as "RuntimeError: [enforce fail at inline_container.cc] unexpected
    # pos"; the checkpoint is serialised in memory and written as one file, so the OS's own error names it.
    # A file-size limit stands in for a full disk (no mount needed).
    code = (
        "import resource, signal, sys, torch\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))\n"
        "from stages.encoder.api import save_checkpoint\n"
        "try:\n"
        "    save_checkpoint(sys.argv[1], {'w': torch.zeros(200_000)})\n"
        "except BaseException as e:\n"
        "    print(type(e).__name__, getattr(e, 'errno', None), getattr(e, 'filename', None))\n")
    target = tmp_path / "models" / "t" / "model.pt"
    out = subprocess.run([sys.executable, "-c", code, str(target)], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[2], timeout=120)
    import errno

    assert out.stdout.split() == ["OSError", str(errno.EFBIG), str(target)], out.stderr
    assert not list(target.parent.iterdir())  # no partial checkpoint, no temp


def test_outputs_that_would_replace_an_input_or_a_sealed_file_are_refused(tmp_path, run_cli):
    from stages.encoder.api import load_encoder
    from stages.localize.poses_io import write_poses
    from tests.evaluate.poses_fixtures import HAND_MADE, make_table

    ws = tmp_path / "ws"
    write_drive(ws / "shards", "d", list(range(6)))
    model = tiny_model(ws / "models" / "m" / "model.pt")
    build_map([open_shard_set("d", ws / "shards" / "d")], load_encoder(model), ws / "maps" / "k", map_name="k",
              model_name="m")
    log = fx.write_mcap_drive(tmp_path / "q.mcap", n_frames=4)
    size = log.stat().st_size
    poses = tmp_path / "p.parquet"
    write_poses(make_table(HAND_MADE, map_keyframes=100), poses)
    rows = next((ws / "maps" / "k" / "v0001").glob("rows-*.parquet"))
    cases = [
        (["localize", log, "--map", "k", "--out", log], f"--out {log} is the log this command reads"),
        (["localize", log, "--map", "k", "--out", tmp_path / "." / "q.mcap"], "is the log this command reads"),
        (["localize", log, "--map", "k", "--out", rows], f"--out {rows} lies inside {ws / 'maps'}, whose files"),
        (["export", poses, "--tum", poses], f"--tum {poses} is the poses file this command reads"),
        (["export", poses, "--tum", tmp_path / "x.txt", "--gt-tum", tmp_path / "x.txt"],
         f"--tum and --gt-tum are the same file {tmp_path / 'x.txt'}; give each its own path"),
        (["evaluate", poses, "--out", ws / "maps" / "k" / "ev"], f"lies inside {ws / 'maps'}, whose files"),
        (["inspect", log, "--preview", log], f"--preview {log} is the log this command reads"),
        (["simulate", "--out", tmp_path / "s.mcap", "--preview", tmp_path / "s.mcap", "--seconds", "1"],
         "--out and --preview are the same file"),
    ]
    for args, message in cases:
        code, _out, err = run_cli(*[str(a) for a in args])
        assert code == 5 and err.count("\n") == 1 and message in err, (args, err)
    assert log.stat().st_size == size and not (tmp_path / "x.txt").exists() and not (tmp_path / "s.mcap").exists()
    assert run_cli("maps", "verify", "k")[0] == 0
    # a place that cannot be written is said before the drive is read and localized
    (tmp_path / "afile").write_text("x")
    code, out, err = run_cli("localize", str(log), "--map", "k", "--out", str(tmp_path / "afile" / "p.parquet"))
    assert code == 74 and "localizing" not in out and err.startswith(f"modalink: error: {tmp_path / 'afile'}"), err
