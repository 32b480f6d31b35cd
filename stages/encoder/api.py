"""Public encoder API: load a trained checkpoint and encode camera images / depth images to descriptors.

    enc = load_encoder(Path("ws/models/tiny/model.pt"))
    d_img = enc.encode_rgb(rgb_uint8_bhw3)      # (B, D) float32, unit L2 norm
    d_map = enc.encode_depth(depth_m_bhw)       # (B, D) float32, 0 = empty pixel

Inputs of any HxW are resized to the model's input size here (RGB INTER_AREA, depth min-of-valid).
"""
from __future__ import annotations

import io
import json
import platform
from collections import deque
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
import torch

from schemas.config import ModelConfig
from schemas.errors import ConfigError, InputError
from schemas.model import MANIFEST_FILE, MODEL_CONTRACT, REQUIRED_KEYS
from stages.encoder.model import DEPTH, RGB, ModaLinkNet, model_config_from_dict
from stages.encoder.preprocess import depth_to_input, rgb_to_input
from stages.io.atomic import atomic_path, sha256_file


def read_checkpoint(path: Path) -> dict[str, Any]:
    """Load a checkpoint dict with ``weights_only=True`` and check its format, contract version and contents.

    Raises:
        InputError: missing, unreadable or not a modalink model file; a model_config that is not valid; weights
            that are not tensors or hold NaN / inf.
        SchemaVersionError: written by a newer major version of the model contract.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"model checkpoint {path} not found; train one with `modalink train`")
    bad_member = _damaged_member(path)
    if bad_member is not None:
        raise InputError(f"{path}: damaged model checkpoint (its {bad_member} fails its CRC-32); retrain or copy it "
                         "again")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - foreign bytes make the safe unpickler raise anything (KeyError, ...)
        raise InputError(f"{path}: not a readable model checkpoint ({type(exc).__name__}); retrain or copy it again") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != MODEL_CONTRACT.name:
        raise InputError(f"{path}: not a modalink model checkpoint (no format {MODEL_CONTRACT.name!r})")
    MODEL_CONTRACT.check(ckpt.get("version", ""), str(path))
    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise InputError(f"{path}: model checkpoint lacks {', '.join(missing)}; it is incomplete, retrain")
    check_model_config(path, ckpt["model_config"])
    check_weights(path, ckpt["state_dict"])
    return ckpt


def _damaged_member(path: Path) -> str | None:
    """The first member of a zip checkpoint whose bytes fail their CRC-32 (torch.load does not check them), or
    None; a file that is not a zip at all is left to torch.load to judge."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
        return None if bad is None else bad.split("/", 1)[-1]  # without the archive's own folder name
    except (zipfile.BadZipFile, OSError, EOFError, ValueError):
        return None
    except Exception:  # noqa: BLE001 - a damaged header makes zipfile raise what it meets (struct.error, ...)
        return "zip directory"


def check_model_config(path: Path, model_config: Any) -> ModelConfig:
    """The checkpoint's ``model_config`` as a valid ModelConfig. A bad value is the file's fault, not the user's
    config: an InputError naming the file (exit 2), not a ConfigError (exit 5)."""
    if not isinstance(model_config, dict):
        raise InputError(f"{path}: model checkpoint's model_config is {type(model_config).__name__}, not a table; "
                         "the file is damaged, retrain or copy it again")
    try:
        return model_config_from_dict(model_config)
    except ConfigError as exc:
        why = str(exc).removeprefix("checkpoint model_config: ")
        raise InputError(f"{path}: bad model_config in the checkpoint ({why}); the file is damaged, retrain or copy "
                         "it again") from None


def check_weights(path: Path, state_dict: Any) -> None:
    """Refuse weights that are not a table of tensors or hold NaN / inf: such a network encodes NaN
    descriptors, and a map or poses computed from them would look like results."""
    if not isinstance(state_dict, dict) or not all(isinstance(v, torch.Tensor) for v in state_dict.values()):
        raise InputError(f"{path}: model checkpoint's state_dict is not a table of tensors; the file is damaged, "
                         "retrain or copy it again")
    bad = next((k for k, v in state_dict.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())), None)
    if bad is not None:
        raise InputError(f"{path}: model weight {bad} holds NaN or inf (a diverged training or a damaged file); "
                         "retrain or copy it again")


def save_checkpoint(path: Path, ckpt: dict[str, Any]) -> str:
    """Atomically ``torch.save`` a checkpoint dict; returns the file's sha256."""
    path = Path(path)
    buf = io.BytesIO()
    torch.save(ckpt, buf)  # in memory first: torch's zip writer reports a full disk as a RuntimeError
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getbuffer())
    return sha256_file(path)


PRECISIONS = ("fp32", "bf16", "auto")


def mkldnn_bf16_available() -> bool:
    """True when oneDNN runs bfloat16 convolutions on this CPU at all: natively, or emulated in AVX-512."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def cpu_has_bf16() -> bool:
    """True when this CPU runs bfloat16 convolutions natively (oneDNN with AVX512-BF16 or AMX on x86,
    the BF16 extension on Arm).

    Why not oneDNN's answer alone: it is also yes on x86 CPUs with AVX-512 but no bf16 instructions, where
    bf16 is emulated; on a 2-core Xeon of that kind the tiny preset trained 279 images/s in bf16 against
    465 in fp32.
    """
    if not mkldnn_bf16_available():
        return False
    if platform.machine().lower() not in ("x86_64", "amd64", "x86", "i386", "i686"):
        return True  # oneDNN's check on Arm is the BF16 extension itself
    native = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    native = [fn for fn in native if fn is not None]
    if not native:  # a torch without these probes: trust oneDNN
        return True
    return any(bool(fn()) for fn in native)


def wants_channels_last(device: str, bf16: bool) -> bool:
    """True when the trunk should run channels_last (NHWC): always for bf16, and on the CPU in fp32 too.

    oneDNN's CPU convolutions and pooling work in NHWC; given NCHW tensors they reorder at every layer. On a
    2-core AVX2 EPYC the tiny preset encoded 1008 vs 553 images/s and trained 125 vs 169-209 ms per step
    (``modalink bench encode``); descriptors agree with NCHW within 1e-7.
    """
    return bf16 or device == "cpu"


def pick_device(device: str) -> str:
    """'auto' -> 'cuda' when available, else 'cpu'."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


class Encoder:
    """A loaded encoder. Attributes: ``config``, ``descriptor_dim``, ``checksum`` (sha256), ``manifest``."""

    def __init__(self, net: ModaLinkNet, config: ModelConfig, checksum: str, manifest: dict,
                 device: str = "cpu", batch_size: int = 16, precision: str = "fp32"):
        if precision not in PRECISIONS:
            raise ConfigError(f"encoder precision {precision!r}: choose one of {', '.join(PRECISIONS)}")
        if precision == "auto":
            precision = "bf16" if device == "cpu" and cpu_has_bf16() else "fp32"
        self.precision = precision
        self.net = net.to(device).eval()
        self.channels_last = wants_channels_last(device, precision == "bf16")
        if self.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        self.config = config
        self.descriptor_dim = int(net.descriptor_dim)
        self.checksum = checksum
        self.manifest = manifest
        self.device = device
        self.batch_size = batch_size

    def _encode(self, x: np.ndarray, modality: str) -> np.ndarray:
        out = np.empty((len(x), self.descriptor_dim), np.float32)
        with torch.inference_mode():
            for i in range(0, len(x), self.batch_size):
                t = torch.from_numpy(x[i:i + self.batch_size]).to(self.device)
                if self.channels_last:
                    t = t.contiguous(memory_format=torch.channels_last)
                if self.precision == "bf16":
                    # bf16 trunk (AMX/AVX512-BF16 convolutions), NMF + NetVLAD in fp32
                    with torch.autocast(t.device.type, dtype=torch.bfloat16):
                        feats = self.net.features(t, modality)
                    d = self.net.head(feats.float())
                else:
                    d = self.net(t, modality)
                out[i:i + len(t)] = d.float().cpu().numpy()
        return out

    def encode_rgb(self, rgb: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 RGB -> (B, D) float32 unit descriptors."""
        rgb = np.asarray(rgb)
        if rgb.ndim == 3:
            rgb = rgb[None]
        if rgb.dtype != np.uint8:
            raise InputError(f"encode_rgb expects uint8 RGB images, got {rgb.dtype}")
        if len(rgb) == 0:
            return np.zeros((0, self.descriptor_dim), np.float32)
        return self._encode(rgb_to_input(rgb, self.config), RGB)

    def encode_depth(self, depth_m: np.ndarray) -> np.ndarray:
        """(B, H, W) float32 depth in metres (0 = empty) -> (B, D) float32 unit descriptors."""
        depth_m = np.asarray(depth_m, dtype=np.float32)
        if depth_m.ndim == 2:
            depth_m = depth_m[None]
        if len(depth_m) == 0:
            return np.zeros((0, self.descriptor_dim), np.float32)
        return self._encode(depth_to_input(depth_m, self.config), DEPTH)


MANIFEST_FIELDS = ("format", "version", "model_config", "train_config", "epoch", "metrics", "shard_sets")


def stopped_before_manifest(ckpt: dict[str, Any], manifest: dict) -> bool:
    """The checkpoint holds a later epoch than its manifest: a training stopped between writing the two."""
    epochs = ckpt.get("epoch"), manifest.get("epoch")
    return all(isinstance(e, int) and not isinstance(e, bool) for e in epochs) and epochs[0] > epochs[1]


def checksum_mismatch(path: Path, ckpt: dict[str, Any], manifest: dict, checksum: str) -> str:
    """The line for a model.pt whose sha256 is not the one its manifest records. Training writes model.pt, then
    the manifest: a run killed between the two leaves a newer checkpoint than the manifest, which resuming
    repairs; any other difference is a damaged or replaced file."""
    head = f"{path}: sha256 {checksum[:12]} is not the {str(manifest.get('checksum'))[:12]} its manifest records"
    epochs = ckpt.get("epoch"), manifest.get("epoch")
    if stopped_before_manifest(ckpt, manifest):
        return (f"{head} (a training stopped after saving epoch {epochs[0]}, before its manifest); finish it with "
                "`modalink train --resume` and the same options")
    return f"{head}: the file was damaged or replaced after training; retrain or copy the model and its manifest again"


def net_from_checkpoint(ckpt: dict[str, Any]) -> tuple[ModaLinkNet, ModelConfig]:
    """Build the network of a checkpoint dict and load its weights."""
    cfg = model_config_from_dict(ckpt["model_config"])
    net = ModaLinkNet(cfg)
    net.load_state_dict(ckpt["state_dict"], strict=True)
    return net, cfg


def model_name_of(path: Path) -> str:
    """The name a model file goes by in maps: its folder for ``<models>/NAME/model.pt``, else the file's stem."""
    path = Path(path)
    return path.parent.name if path.name == "model.pt" else path.stem


def load_encoder(path: Path, device: str = "cpu", precision: str = "fp32") -> Encoder:
    """Load ``model.pt`` (``weights_only=True``) into an :class:`Encoder` on ``device``.

    ``precision``: 'fp32' (default; bit-identical across batch splits), 'bf16' (the trunk in bfloat16,
    about 3x faster on CPUs with AMX/AVX512-BF16; descriptors differ from fp32 by ~1e-4) or 'auto'
    (bf16 where the CPU has it).

    Raises:
        InputError: the file is missing, corrupt or not a modalink model.
        SchemaVersionError: the file was written by a newer model contract.
    """
    path = Path(path)
    ckpt = read_checkpoint(path)
    checksum = sha256_file(path)
    manifest = model_manifest(path, ckpt, checksum)
    try:
        net, cfg = net_from_checkpoint(ckpt)
    except (RuntimeError, TypeError, KeyError) as exc:
        raise InputError(f"{path}: model weights do not match its config ({str(exc).splitlines()[0]}); retrain") from None
    return Encoder(net, cfg, checksum, manifest, device=pick_device(device), precision=precision)


def model_manifest(path: Path, ckpt: dict[str, Any], checksum: str, resuming: bool = False) -> dict:
    """The ``manifest.json`` beside ``path`` (with ``checksum`` added), checked to describe this very file.

    Training writes the checkpoint's sha256 into it, so a model.pt that was damaged, replaced or retrained
    apart from its manifest is refused here, before a map is built from it. Without a manifest (a model file
    copied on its own) the checkpoint's own metadata stands in.

    ``resuming``: the one mismatch ``train --resume`` repairs (a checkpoint newer than its manifest) is let
    through, as the checkpoint's own metadata with ``manifest_behind`` True.

    Raises:
        InputError: the manifest is unreadable, or it names this file with another sha256.
    """
    mpath = Path(path).parent / MANIFEST_FILE
    own = dict({k: ckpt.get(k) for k in MANIFEST_FIELDS}, checksum=checksum)  # the checkpoint's own metadata
    if not mpath.is_file():
        return own
    try:
        manifest = json.loads(mpath.read_bytes())
    except (OSError, ValueError) as exc:  # ValueError: bad JSON or bytes that are not UTF-8
        raise InputError(f"{mpath}: not a readable model manifest ({type(exc).__name__}); retrain or copy "
                         f"{Path(path).name} and its manifest again") from None
    if not isinstance(manifest, dict):
        raise InputError(f"{mpath}: not a model manifest (a {type(manifest).__name__}, not a table); retrain or copy "
                         f"{Path(path).name} and its manifest again")
    if manifest.get("format") != MODEL_CONTRACT.name or manifest.get("file", Path(path).name) != Path(path).name:
        return own  # another file's manifest (a model.pt copied into a foreign folder)
    if manifest.get("checksum") != checksum:
        if resuming and stopped_before_manifest(ckpt, manifest):
            return dict(own, manifest_behind=True)
        raise InputError(checksum_mismatch(path, ckpt, manifest, checksum))
    return dict(manifest, checksum=checksum)


def encode_batches(encoder: Any, modality: str, items: Iterable[tuple[Any, np.ndarray]]) -> Iterator[tuple[Any, np.ndarray]]:
    """``(tag, batch)`` pairs -> ``(tag, descriptors)`` in order.

    When the encoder offers ``map(modality, batches)`` (the executors' pooled encoders: process pool or Ray
    actors), batches are pipelined, several in flight on every worker; each batch is still encoded whole
    by one worker, so the descriptors are the same bits as one batch at a time.
    """
    mapper = getattr(encoder, "map", None)
    if mapper is None:
        for tag, x in items:
            yield tag, (encoder.encode_depth(x) if modality == "depth" else encoder.encode_rgb(x))
        return
    tags: deque = deque()

    def arrays() -> Iterator[np.ndarray]:
        for tag, x in items:
            tags.append(tag)
            yield x

    for d in mapper(modality, arrays()):
        yield tags.popleft(), d
