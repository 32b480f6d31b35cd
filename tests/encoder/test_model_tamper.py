"""A damaged, replaced or crafted model file is refused in one line naming it (exit 2), before a map is built
from it: foreign bytes, a bad model_config, NaN weights, a model.pt whose sha256 is not its manifest's."""
from __future__ import annotations

import struct
import sys
import zipfile
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from index.map_fixtures import tiny_model, write_drive  # noqa: E402

from stages.training.checkpointing import save_model  # noqa: E402


def _trained_like(ws: Path, name: str = "m", seed: int = 0, epoch: int = 3) -> Path:
    """A workspace model as `modalink train` leaves it: model.pt with every checkpoint key and its manifest."""
    path = tiny_model(ws / "models" / name / "model.pt", seed=seed)
    ckpt = torch.load(path, weights_only=True)
    ckpt.update(train_config={}, epoch=epoch, step=epoch * 10, metrics={"history": []}, shard_sets=[])
    save_model(path, ckpt, descriptor_dim=1, keyframes={"train": 4, "val": 0})
    return path


@pytest.fixture
def ws(tmp_path) -> Path:
    """tmp_path/ws (run_cli's workspace) with one drive and one trained-like model ``m``."""
    root = tmp_path / "ws"
    write_drive(root / "shards", "d", list(range(4)))
    _trained_like(root)
    return root


def _resave(path: Path, **changes) -> None:
    """Rewrite model.pt with ``changes`` applied (a crafted checkpoint; the manifest is left as it was)."""
    ckpt = torch.load(path, weights_only=True)
    ckpt.update(changes)
    torch.save(ckpt, path)


def _flip_in_weights(path: Path) -> None:
    """Flip one byte in the middle of the largest tensor's stored data (a zip member torch does not checksum)."""
    with zipfile.ZipFile(path) as z:
        info = max(z.infolist(), key=lambda i: i.file_size)
    data = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26:info.header_offset + 30])
    start = info.header_offset + 30 + name_len + extra_len
    data[start + info.file_size // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _build(run_cli):
    return run_cli("build-map", "--model", "m", "--name", "x", "--drives", "d")


def _refused(run_cli, ws: Path, fragment: str) -> None:
    code, out, err = _build(run_cli)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("modalink: error: ") and fragment in err, err
    assert not (ws / "maps" / "x").exists() or not any((ws / "maps" / "x").glob("v*"))


def test_a_bit_flipped_model_is_refused_by_its_crc_with_or_without_its_manifest(run_cli, ws):
    path = ws / "models" / "m" / "model.pt"
    _flip_in_weights(path)  # torch still loads it; the descriptors would be wrong
    with zipfile.ZipFile(path) as z:
        member = max(z.infolist(), key=lambda i: i.file_size).filename.split("/", 1)[1]
    line = f"{path}: damaged model checkpoint (its {member} fails its CRC-32); retrain or copy it again"
    _refused(run_cli, ws, line)
    (ws / "models" / "m" / "manifest.json").unlink()  # a model file used on its own (--model FILE)
    _refused(run_cli, ws, line)


def test_a_model_whose_bytes_are_sound_but_not_its_manifests_is_refused(run_cli, ws):
    path = ws / "models" / "m" / "model.pt"
    ckpt = torch.load(path, weights_only=True)
    next(iter(ckpt["state_dict"].values())).add_(0.05)  # edited weights, saved whole (CRCs agree)
    torch.save(ckpt, path)
    _refused(run_cli, ws, f"{path}: sha256 ")
    _refused(run_cli, ws, "its manifest records: the file was damaged or replaced after training; retrain or copy "
                          "the model and its manifest again")


def test_a_model_replaced_by_another_is_refused(run_cli, ws):
    other = _trained_like(ws, "other", seed=1)
    (ws / "models" / "m" / "model.pt").write_bytes(other.read_bytes())
    _refused(run_cli, ws, "its manifest records: the file was damaged or replaced after training")


def test_a_manifest_older_than_its_model_says_to_resume(run_cli, ws):
    path = ws / "models" / "m" / "model.pt"
    _resave(path, epoch=4)  # a training killed between writing model.pt and its manifest
    _refused(run_cli, ws, "(a training stopped after saving epoch 4, before its manifest); finish it with "
                          "`modalink train --resume` and the same options")


@pytest.mark.parametrize("content", [b"garbage", b"\xff\xfe\x00binary", b"[1, 2]"])
def test_an_unreadable_model_manifest_is_refused(run_cli, ws, content):
    (ws / "models" / "m" / "manifest.json").write_bytes(content)
    _refused(run_cli, ws, f"{ws / 'models' / 'm' / 'manifest.json'}: not a")


def test_a_model_without_manifest_still_loads(run_cli, ws):
    (ws / "models" / "m" / "manifest.json").unlink()
    code, _, err = _build(run_cli)
    assert code == 0, err


@pytest.mark.parametrize("content", [b"hello", b"\x80\x02}q\x00.", b"PK\x03\x04" + b"\x00" * 40])
def test_foreign_bytes_are_not_a_readable_checkpoint(run_cli, ws, content):
    (ws / "models" / "m" / "model.pt").write_bytes(content)
    _refused(run_cli, ws, f"{ws / 'models' / 'm' / 'model.pt'}: not a readable model checkpoint (")


def test_a_crafted_model_config_is_the_files_fault(run_cli, ws):
    path = ws / "models" / "m" / "model.pt"
    (ws / "models" / "m" / "manifest.json").unlink()
    config = torch.load(path, weights_only=True)["model_config"]
    _resave(path, model_config=None)
    _refused(run_cli, ws, f"{path}: model checkpoint's model_config is NoneType, not a table; the file is damaged")
    _resave(path, model_config={**config, "width": -4})  # exit 2 naming the file, not a config error (5)
    _refused(run_cli, ws, f"{path}: bad model_config in the checkpoint (model.width -4: give an integer >= 1); "
                          "the file is damaged, retrain or copy it again")
    _resave(path, model_config={**config, "input_height": 1_000_000})  # would be out of memory, not a line
    _refused(run_cli, ws, f"{path}: bad model_config in the checkpoint (model.input_height 1000000: give an integer "
                          "<= 8192); the file is damaged")


def test_nan_weights_and_non_tensor_weights_are_refused(run_cli, ws):
    path = ws / "models" / "m" / "model.pt"
    (ws / "models" / "m" / "manifest.json").unlink()
    state = torch.load(path, weights_only=True)["state_dict"]
    first = next(k for k, v in state.items() if v.is_floating_point())
    _resave(path, state_dict={**state, first: torch.full_like(state[first], float("nan"))})
    _refused(run_cli, ws, f"{path}: model weight {first} holds NaN or inf (a diverged training or a damaged file)")
    _resave(path, state_dict={**state, first: [1, 2, 3]})
    _refused(run_cli, ws, f"{path}: model checkpoint's state_dict is not a table of tensors")
