"""End-to-end localize rate (images/s): read camera images from a log, FoV crop, encode, search.

The query log is a simulated drive (stages.simulate, written once into ``work_dir``). The model is either
the workspace's map model (``workspace``) or an untrained network of each preset -- speed does not depend
on the weights. The map is the workspace's (``workspace``) or a flat index of random unit descriptors
of the preset's dimension (``map_keyframes`` of them), so the figure covers search too.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def _untrained_encoder(preset_name: str, seed: int = 0):
    import torch

    from schemas.config import ModelConfig
    from stages.encoder.api import Encoder
    from stages.encoder.model import ModaLinkNet

    presets = {"paper": ModelConfig(),
               "tiny": ModelConfig(preset="tiny", width=16, blocks=(1, 1, 1), input_width=320, input_height=64,
                                   nmf_components=16, nmf_iterations=8, netvlad_clusters=16)}
    cfg = presets[preset_name]
    torch.manual_seed(seed)
    net = ModaLinkNet(cfg)
    return Encoder(net, cfg, checksum=f"untrained-{preset_name}", manifest={})


def _random_map(dim: int, n: int, seed: int = 0):
    from schemas.map import IndexSpec, MapManifest
    from stages.index.faiss_index import build_index, normalise, plan_index
    from stages.index.loaded import LoadedMap

    rng = np.random.default_rng(seed)
    x = normalise(rng.standard_normal((n, dim), dtype=np.float32))
    spec: IndexSpec = plan_index("flat", n, dim)
    manifest = MapManifest(name="bench", version="v0001", created_utc="", model_name="bench", model_checksum="",
                           model_config={}, preset="", descriptor_dim=dim, index={}, keyframe_count=n, drives=["bench-map"],
                           world_frame="map", fov={}, shard_sets={}, shard_set_sha256={}, fingerprint="")
    pose = np.zeros((n, 7))
    pose[:, 0] = 5.0 * np.arange(n)
    pose[:, 6] = 1.0
    return LoadedMap(folder=Path("."), manifest=manifest, spec=spec, index=build_index(spec, x),
                     drive=np.asarray(["bench-map"] * n, dtype=object), keyframe_index=np.arange(n, dtype=np.int32),
                     stamp_ns=np.zeros(n, np.int64), pose=pose)


def bench_localize(work_dir: Path = Path("bench-out") / "localize", quick: bool = False, workspace: str | None = None,
                   map_ref: str | None = None, presets: tuple[str, ...] = ("tiny", "paper"), seconds: float = 8.0,
                   rate_hz: float = 4.0, map_keyframes: int = 2000, batch_size: int = 16) -> dict:
    """images/s of `localize` on a simulated drive, per preset (or for the workspace's map and model)."""
    import torch

    from schemas.config import FovConfig
    from stages.localize.run import localize_log

    if quick:
        seconds, presets = min(seconds, 4.0), tuple(p for p in presets if p == "tiny") or presets[:1]
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    log = work_dir / f"query_{seconds:g}s_{rate_hz:g}hz.mcap"
    if not log.is_file():
        from stages.simulate.drive import SimulateConfig, simulate_drive

        simulate_drive(SimulateConfig(town=0, drive=1, seconds=seconds, rate_hz=rate_hz, odom_rate_hz=max(50.0, rate_hz)), log)
    out: dict = {"setup": {"log": log.name, "torch_threads": torch.get_num_threads(), "batch_size": batch_size}}
    runs: list[tuple[str, object, object, FovConfig]] = []
    if workspace:
        from stages.encoder.api import load_encoder
        from stages.index.loaded import open_map
        from stages.index.store import resolve

        folder, m = resolve(Path(workspace) / "maps", map_ref)
        lmap = open_map(folder)
        enc = load_encoder(Path(workspace) / "models" / m.model_name / "model.pt")
        runs.append((f"{m.name}_{m.version}", enc, lmap, FovConfig()))
    else:
        for p in presets:
            enc = _untrained_encoder(p)
            fov = FovConfig(out_width=enc.config.input_width, out_height=enc.config.input_height)
            runs.append((p, enc, _random_map(enc.descriptor_dim, map_keyframes), fov))
    for name, enc, lmap, fov in runs:
        if not lmap.manifest.fov:
            lmap.manifest.fov = {"out_width": fov.out_width, "out_height": fov.out_height}
        count = {"n": 0}
        t0 = time.perf_counter()
        cols, _w = localize_log(log, lmap, enc, fov=fov, batch_size=batch_size,
                                on_progress=lambda n: count.__setitem__("n", count["n"] + n))
        wall = time.perf_counter() - t0
        n = len(cols["stamp_ns"])
        out[name] = {"images": n, "wall_s": wall, "images_per_s": n / wall if wall > 0 else None,
                     "descriptor_dim": int(enc.descriptor_dim), "map_keyframes": int(lmap.manifest.keyframe_count)}
    return out
