"""Incremental map version figure: add one new drive to a large map vs rebuild the whole map, same run.

The existing map (``n_existing`` keyframes in drives of ``drive_len``) is a real map version published
by the real ``build_map`` from real shard sets, but its descriptors are synthetic (the NetVLAD-like
generator of :mod:`stages.bench.search`) and its shard images are 8x2 placeholders: encoding 100k real
images would take hours here. The synthetic encoder carries the real model's checksum, so the new
version's build treats those drives as encoded by that model and copies their rows. The new drive
(``n_new`` keyframes of 320x64 depth images with facade blocks) is encoded by the real tiny encoder.

incremental_s   the real ``build_map`` of the next version (link n_existing rows' drive files, encode n_new);
                ``incremental_encode_s`` is the encoder's share of it
rebuild_s       a real ``build_map(rebuild=True)`` of the same inputs with the existing drives' rows
                produced by the synthetic encoder (its generation time subtracted), plus those rows'
                encoding at the real encoder's rate measured in the same run on the new drive's
                images. Placeholder images decode faster than real ones: the figure favours the rebuild.
open_incremental_s  opening the incremental version for search (sha256 of every file, index built / filled).
Search answers: flat -- the two maps' top-1 ids for every query (identical expected); compact -- recall@1
of each (the incremental one keeps the parent's PCA / IVF, the rebuild trains afresh).
"""
from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from schemas.shard import MASK_EMPTY, MASK_MEASURED, SHARD_SET_CONTRACT, KeyframeRecord
from schemas.versioning import seal
from stages.bench.search import _Places
from stages.index.build import build_map, open_shard_set
from stages.index.loaded import open_map
from stages.shards.writer import write_records

W, H = 320, 64
_K = np.array([[160.0, 0, 160.0], [0, 160.0, 32.0], [0, 0, 1.0]])


def _T(x_m: float, y_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[0, 3], T[1, 3] = x_m, y_m
    return T


def _facades(place: int) -> np.ndarray:
    rng = np.random.default_rng(7000 + place)
    d = np.zeros((H, W), np.float32)
    for i, (depth, top) in enumerate(zip(rng.uniform(4.0, 40.0, 10), rng.integers(0, H // 2, 10))):
        d[top:, i * W // 10:(i + 1) * W // 10] = depth
    return d


def _record(drive: str, k: int, depth: np.ndarray, y_m: float) -> KeyframeRecord:
    from stages.encoder.preprocess import (
        GREY_MEAN,
        GREY_STD,
        IMAGENET_MEAN,
        IMAGENET_STD,
    )

    h, w = depth.shape
    unit = np.where(depth > 0, 1.0 - np.clip(depth, 0, 80) / 80.0, 0.0)  # an RGB image the encoder sees as the depth
    x = (unit - GREY_MEAN) / GREY_STD
    rgb = np.clip(np.rint(255.0 * (IMAGENET_MEAN[None, None] + IMAGENET_STD[None, None] * x[..., None])), 0, 255).astype(np.uint8)
    T = _T(5.0 * k, y_m)
    return KeyframeRecord(
        drive_id=drive, keyframe_index=k, frame_index=k, stamp_ns=1_700_000_000 * 10**9 + k * 10**9,
        lidar_stamp_ns=1_700_000_000 * 10**9 + k * 10**9, travelled_m=5.0 * k, T_world_cam=T, T_world_lidar=T,
        T_cam_lidar=np.eye(4), K=_K, rgb=rgb, depth_m=depth, mask=np.where(depth > 0, MASK_MEASURED, MASK_EMPTY).astype(np.uint8),
        scan_xyz=np.zeros((0, 3), np.float32), crop_top=0, crop_bottom=h, source_width=w, source_height=h, K_source=_K,
        world_frame="map", source=f"{drive}.mcap", camera_topic="/cam", lidar_topic="/lidar")


def _manifest(folder: Path, drive: str, n: int) -> None:
    from stages.shards.verify import describe_parts

    doc = {"parts": describe_parts(sorted(folder.glob("part-*.parquet"))), "schema": SHARD_SET_CONTRACT.name, "schema_version": str(SHARD_SET_CONTRACT), "drive_id": drive,
           "config": {"fov": {"out_width": W, "out_height": H}}, "world_frame": "map", "counts": {"keyframes": n}}
    (folder / "manifest.json").write_text(json.dumps(seal(doc), indent=2, sort_keys=True) + "\n")


def _fleet_drive(shards: Path, template: pa.Table, drive: str, index: int, n: int) -> None:
    """A real shard set of ``n`` keyframes whose pixels are one replicated 8x2 placeholder (dictionary-encoded)."""
    folder = shards / drive
    folder.mkdir(parents=True)
    t = template.take(pa.array(np.zeros(n, np.int64)))
    k = np.arange(n)
    for name, values in (("drive_id", pa.array([drive] * n)), ("keyframe_index", pa.array(k.astype(np.int32))),
                         ("stamp_ns", pa.array(1_690_000_000 * 10**9 + index * 10**12 + k * 10**9)),
                         ("frame_index", pa.array(k.astype(np.int32)))):
        if name in t.schema.names:
            i = t.schema.get_field_index(name)
            t = t.set_column(i, t.schema.field(name), values.cast(t.schema.field(name).type))
    pq.write_table(t, folder / "part-00000.parquet", compression="zstd")
    _manifest(folder, drive, n)


class _SyntheticEncoder:
    """Synthetic descriptors, in call order, under the real model's identity (checksum, dim, precision)."""

    def __init__(self, real, places: _Places, n_synthetic: int):
        self.real, self.places, self.n_synthetic, self.row, self.gen_s = real, places, n_synthetic, 0, 0.0
        self.checksum, self.descriptor_dim, self.config = real.checksum, real.descriptor_dim, real.config
        self.precision = getattr(real, "precision", "fp32")

    def encode_depth(self, depth_m: np.ndarray) -> np.ndarray:
        if self.row >= self.n_synthetic:
            return self.real.encode_depth(depth_m)
        t0 = time.perf_counter()
        b = len(depth_m)
        out = self.places.embed(self.places.latent(self.row, b), 2, self.row)
        self.row += b
        self.gen_s += time.perf_counter() - t0
        return out

    def encode_rgb(self, rgb: np.ndarray) -> np.ndarray:
        return self.real.encode_rgb(rgb)


class _TimedEncoder:
    """The real encoder, timing its depth encoding (the part of an add that does not depend on the map)."""

    def __init__(self, real):
        self.real, self.encode_s = real, 0.0
        self.checksum, self.descriptor_dim, self.config = real.checksum, real.descriptor_dim, real.config
        self.precision = getattr(real, "precision", "fp32")

    def encode_depth(self, depth_m: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        out = self.real.encode_depth(depth_m)
        self.encode_s += time.perf_counter() - t0
        return out

    def encode_rgb(self, rgb: np.ndarray) -> np.ndarray:
        return self.real.encode_rgb(rgb)


def _workspace(work: Path, n_existing: int, n_new: int, drive_len: int):
    shards = work / "shards"
    write_records(shards / "new", [_record("new", k, _facades(k), 1e4) for k in range(n_new)], rows_per_part=64)
    _manifest(shards / "new", "new", n_new)
    write_records(work / "tpl", [_record("tpl", 0, np.full((2, 8), 10.0, np.float32), 0.0)], rows_per_part=8)
    template = pq.read_table(next((work / "tpl").glob("part-*.parquet")))
    fleet = [f"f{i:04d}" for i in range(n_existing // drive_len)]
    for i, d in enumerate(fleet):
        _fleet_drive(shards, template, d, i, drive_len)
    return [open_shard_set(d, shards / d) for d in fleet], open_shard_set("new", shards / "new")


def _new_drive_queries(real, n_new: int, n_q: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera descriptors of new-drive keyframes (RGB rendered from the same facades) and their keyframe index."""
    k = np.random.default_rng(seed).choice(n_new, size=min(n_q, n_new), replace=False)
    rgb = np.stack([_record("q", int(i), _facades(int(i)), 0.0).rgb for i in k])
    return real.encode_rgb(rgb), k


def bench_incremental(work_dir: Path = Path("bench-out/incremental"), n_existing: int = 100_000, n_new: int = 240,
                      drive_len: int = 250, kinds: tuple[str, ...] = ("flat", "compact"), n_queries: int = 500,
                      batch_size: int = 64, quick: bool = False, seed: int = 0,
                      on_progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Figures for adding an ``n_new``-keyframe drive to an ``n_existing``-keyframe map vs a full rebuild."""
    from stages.bench.localize import _untrained_encoder

    if quick:
        n_existing, n_new, n_queries = min(n_existing, 20_000), min(n_new, 60), min(n_queries, 200)
    say = on_progress or (lambda s: None)
    work = Path(work_dir)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    fleet, new = _workspace(work, n_existing, n_new, drive_len)
    real = _untrained_encoder("tiny", seed)
    places = _Places(real.descriptor_dim, rank=128, noise=1.0, gap=0.5, seed=seed, rho=0.97, drive_len=drive_len)
    n_fleet = len(fleet) * drive_len
    fleet_ids = np.random.default_rng(seed).choice(n_fleet, size=n_queries, replace=False)
    q_fleet = places.queries(fleet_ids, 4096)
    q_new, k_new = _new_drive_queries(real, n_new, max(20, n_queries // 10), seed)
    out: dict[str, Any] = {"setup": {"existing_keyframes": n_fleet, "new_keyframes": n_new, "drives": len(fleet) + 1,
                                     "descriptor_dim": real.descriptor_dim, "model": "tiny (untrained)", "batch_size": batch_size}}
    t0 = time.perf_counter()
    real.encode_depth(np.stack([_facades(i) for i in range(batch_size)]))  # warm-up
    rates = []
    for r in range(3):
        depth = np.stack([_facades(1000 + r * batch_size + i) for i in range(batch_size)])
        t0 = time.perf_counter()
        real.encode_depth(depth)
        rates.append(batch_size / (time.perf_counter() - t0))
    rate = float(np.median(rates))
    out["setup"]["encode_images_per_s"] = round(rate, 1)
    for kind in kinds:
        say(f"{kind}: publishing the existing {n_fleet}-keyframe map")
        maps = work / "maps"
        common = {"map_name": kind, "model_name": "tiny", "index_kind": kind, "batch_size": batch_size}
        build_map(fleet, _SyntheticEncoder(real, places, n_fleet), maps / kind, **common)
        say(f"{kind}: adding the {n_new}-keyframe drive")
        timed = _TimedEncoder(real)
        t0 = time.perf_counter()
        inc = build_map(fleet + [new], timed, maps / kind, **common)
        inc_s = time.perf_counter() - t0
        say(f"{kind}: full rebuild of the same inputs")
        synth = _SyntheticEncoder(real, places, n_fleet)
        t0 = time.perf_counter()
        reb = build_map(fleet + [new], synth, maps / kind, rebuild=True, **common)
        rebuild_pipeline_s = time.perf_counter() - t0 - synth.gen_s
        rebuild_s = rebuild_pipeline_s + n_fleet / rate
        out[kind] = _compare(maps / kind / inc.version, maps / kind / reb.version, q_fleet, fleet_ids, q_new, k_new, n_fleet, drive_len)
        out[kind].update({"incremental_s": round(inc_s, 2), "incremental_encode_s": round(timed.encode_s, 2),
                          "rebuild_s": round(rebuild_s, 1),
                          "rebuild_measured_part_s": round(rebuild_pipeline_s, 2),
                          "rebuild_existing_encode_s": round(n_fleet / rate, 1), "speedup": round(rebuild_s / inc_s, 1)})
    shutil.rmtree(work, ignore_errors=True)
    return out


def _compare(inc_dir: Path, reb_dir: Path, q_fleet, fleet_ids, q_new, k_new, n_fleet: int, drive_len: int) -> dict[str, Any]:
    """Search answers of the incremental and the rebuilt version on the same queries."""
    t0 = time.perf_counter()
    a = open_map(inc_dir)  # what localize pays: verify every file's sha256, build / fill the index
    open_s = time.perf_counter() - t0
    b = open_map(reb_dir)
    same_rows = _descriptor_bytes(inc_dir) == _descriptor_bytes(reb_dir)
    res = {"version_incremental": inc_dir.name, "version_rebuild": reb_dir.name, "descriptors_identical": same_rows,
           "index_trained_by": {"incremental": a.manifest.index_trained_by, "rebuild": b.manifest.index_trained_by},
           "factory": a.spec.factory, "open_incremental_s": round(open_s, 2)}
    q = np.concatenate([q_fleet, q_new])
    truth = np.concatenate([fleet_ids, n_fleet + k_new])
    ids_a, ids_b = a.search(q, 1)[1][:, 0], b.search(q, 1)[1][:, 0]
    res["top1_identical_share"] = round(float(np.mean(ids_a == ids_b)), 4)

    def recall(ids):
        return float(np.mean((ids // drive_len == truth // drive_len) & (np.abs(ids - truth) <= 2)))

    res["recall1_incremental"], res["recall1_rebuild"] = round(recall(ids_a), 4), round(recall(ids_b), 4)
    res["recall1_gap_points"] = round(100 * abs(res["recall1_incremental"] - res["recall1_rebuild"]), 2)
    return res


def _descriptor_bytes(version_dir: Path) -> bytes:
    from stages.index.layout import read_rows
    from stages.index.store import read_manifest

    col = read_rows(version_dir, read_manifest(version_dir), ["descriptor"]).column("descriptor").combine_chunks()
    return col.flatten().to_numpy(zero_copy_only=False).tobytes()
