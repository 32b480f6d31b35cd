"""`modalink train` on a workspace of synthetic shards: outputs, resume, refusals."""
from __future__ import annotations

import json

import numpy as np
import pytest

from stages.encoder.api import cpu_has_bf16, load_encoder
from stages.training.augment import augmented_depth
from pipeline.config import preset
from synthetic import drive_records, make_street, write_drives

SMALL = ["--preset", "tiny", "--set", "model.input_width=64", "--set", "model.input_height=32",
         "--set", "train.batch_size=8", "--set", "train.negatives=2", "--set", "train.negative_radius_m=10"]


def test_train_command_writes_model_and_resumes(run_cli, tmp_path):
    code, out, err = run_cli("train", *SMALL)
    assert code == 6 and "no ingested drives in" in err
    write_drives(tmp_path / "ws" / "shards", {"a": 0.0, "b": 2.5}, count=12, width=64, height=32)
    code, out, err = run_cli("train", *SMALL, "--epochs", "1", "--drives", "a,b")
    assert code == 0, err
    assert "training tiny on 2 drive(s): 16 train / 8 validation keyframes, device cpu" in out
    precision = "bf16" if cpu_has_bf16() else "fp32"  # "auto": bf16 only where the CPU has it natively
    assert f"device cpu ({precision}, channels_last, " in out
    model = tmp_path / "ws" / "models" / "tiny" / "model.pt"
    manifest = json.loads((model.parent / "manifest.json").read_text())
    assert manifest["epoch"] == 1 and manifest["descriptor_dim"] == 1280 + 256
    assert [s["drive_id"] for s in manifest["shard_sets"]] == ["a", "b"]
    assert load_encoder(model).checksum == manifest["checksum"]
    code, out, err = run_cli("train", *SMALL, "--epochs", "1")
    assert code == 6 and "model.pt exists; pass --resume to continue training it" in err
    code, out, err = run_cli("train", *SMALL, "--epochs", "1", "--resume")
    assert code == 0 and "already trained for 1 epochs (asked 1); nothing to do" in out
    code, out, err = run_cli("train", *SMALL, "--epochs", "2", "--resume")
    assert code == 0 and "resuming at epoch 1" in out and "epoch 2:" in out
    assert json.loads((model.parent / "manifest.json").read_text())["epoch"] == 2
    code, out, err = run_cli("train", *SMALL, "--drives", "zz")
    assert code == 6 and "drive(s) zz not in" in err
    code, out, err = run_cli("train", *SMALL, "--name", "x", "--out", str(tmp_path / "m.pt"))
    assert code == 5 and "give either --name or --out, not both" in err


def test_resume_refuses_a_checkpoint_its_manifest_does_not_describe(run_cli, tmp_path):
    import torch

    write_drives(tmp_path / "ws" / "shards", {"a": 0.0, "b": 2.5}, count=12, width=64, height=32)
    assert run_cli("train", *SMALL, "--epochs", "1")[0] == 0
    model = tmp_path / "ws" / "models" / "tiny" / "model.pt"
    good = model.read_bytes()
    ckpt = torch.load(model, weights_only=True)
    next(iter(ckpt["state_dict"].values())).add_(1.0)  # replaced weights, same epoch
    torch.save(ckpt, model)
    code, _out, err = run_cli("train", *SMALL, "--epochs", "2", "--resume")
    assert code == 2 and "its manifest records: the file was damaged or replaced after training" in err, err
    assert json.loads((model.parent / "manifest.json").read_text())["epoch"] == 1  # nothing rewritten
    # a checkpoint a stopped run saved after its manifest (a later epoch): the case --resume repairs
    model.write_bytes(good)
    ckpt = torch.load(model, weights_only=True)
    ckpt["epoch"] = 2
    torch.save(ckpt, model)
    code, out, err = run_cli("train", *SMALL, "--epochs", "2", "--resume")
    assert code == 0 and "already trained for 2 epochs (asked 2); nothing to do" in out, err
    assert load_encoder(model).manifest["epoch"] == 2  # the manifest is repaired: the model is usable again


def test_train_from_python_names_what_it_wrote(tmp_path):
    """The stage API: config and paths in, a result naming the model, the manifest and the epochs."""
    from pipeline.config import build_config
    from stages.training.api import TrainPaths, train

    write_drives(tmp_path / "shards", {"a": 0.0, "b": 2.5}, count=12, width=64, height=32)
    cfg = build_config("tiny", overrides=[*SMALL[3::2], "train.epochs=1"])  # SMALL's --set values
    paths = TrainPaths((("a", tmp_path / "shards" / "a"), ("b", tmp_path / "shards" / "b")), tmp_path / "m" / "model.pt")
    starts = []
    res = train(cfg, paths, on_start=starts.append)
    assert res.model == tmp_path / "m" / "model.pt" and res.manifest == tmp_path / "m" / "manifest.json"
    assert (res.epochs, res.train_keyframes, res.val_keyframes, res.nothing_to_do) == (1, 16, 8, None)
    assert [s.steps for s in starts] == [2] and starts[0].resumed_at_epoch is None  # 16 keyframes, batches of 8
    manifest = json.loads(res.manifest.read_text())
    assert manifest["epoch"] == 1 and load_encoder(res.model).checksum == manifest["checksum"]
    assert len(res.history) == 1 and res.last_recall_at_1 == res.history[0]["recall_at_1"]
    again = train(cfg, paths, resume=True, on_start=starts.append)
    assert again.nothing_to_do == "trained" and again.epochs == 1 and len(starts) == 1


def test_augmentation_reprojects_the_cloud():
    street = make_street(3, 60)
    rec = drive_records(street, "a", 0.0, 1, 160, 32, seed=0)[0]
    fov = preset("tiny").fov
    rng = np.random.default_rng(0)
    same = augmented_depth(rec.scan_xyz, rec.T_cam_lidar, rec.K, 160, 32, rng, 0.0, 0.0, fov)
    # the synthetic cloud is the stored depth back-projected at every 2nd pixel: an unperturbed
    # re-projection lands only on valid stored pixels (every 2nd column, completed down the column) and
    # near the optical axis its range equals the stored z depth
    assert ((same > 0) <= (rec.depth_m > 0)).all()
    assert (same > 0).mean() == pytest.approx(0.375, abs=0.02)
    centre = (same[:, 78:82] > 0)
    assert np.median(np.abs(same[:, 78:82][centre] - rec.depth_m[:, 78:82][centre])) < 0.1
    moved = augmented_depth(rec.scan_xyz, rec.T_cam_lidar, rec.K, 160, 32, rng, 5.0, 0.1, fov)
    assert moved.shape == (32, 160) and not np.allclose(moved, same)
    assert augmented_depth(np.zeros((0, 3), np.float32), rec.T_cam_lidar, rec.K, 160, 32, rng, 5.0, 0.1, fov) is None


def test_a_second_train_into_the_same_model_is_refused_while_the_first_runs(run_cli, tmp_path):
    import fcntl
    import os

    write_drives(tmp_path / "ws" / "shards", {"a": 0.0, "b": 2.5}, count=12, width=64, height=32)
    model_dir = tmp_path / "ws" / "models" / "tiny"
    model_dir.mkdir(parents=True)
    lock = model_dir / ".model.pt.lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # what a running train holds
    try:
        code, _out, err = run_cli("train", *SMALL, "--epochs", "1")
    finally:
        os.close(fd)
    assert code == 6 and err == (f"modalink: error: {model_dir / 'model.pt'}: another train is writing this model now "
                                 f"({lock}); wait for it to finish, or train into another --name\n"), err
    assert not (model_dir / "model.pt").exists()
    assert run_cli("train", *SMALL, "--epochs", "1")[0] == 0
