"""Two-view test maps: a one-view map built by `build-map`, republished through the map store with a
180 deg view per keyframe whose depth image is given (what the car would see looking backwards)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from schemas.map import DESCRIPTORS_NAME, INDEX_NAME, MANIFEST_NAME, descriptors_schema
from stages.index.faiss_index import (
    build_index,
    normalise,
    plan_index,
    save_index,
    spec_dict,
)
from stages.index.geometry import pose_columns
from stages.index.store import publish_version, read_manifest
from stages.io.atomic import sha256_file

R_YAW_180 = np.diag([-1.0, -1.0, 1.0])  # a half turn about the world's (= the vehicle's) up axis


def add_back_views(version_dir: Path, encoder, back_depth_m: list[np.ndarray]) -> str:
    """Publish the next version of ``version_dir``'s map with a 180 deg view per keyframe (rows keyframe-major).

    ``back_depth_m[i]`` is the depth image of the i-th row's keyframe seen backwards; that view's pose is
    the real camera's, turned 180 deg about the up axis. Returns the new version's name.
    """
    version_dir = Path(version_dir)
    m = read_manifest(version_dir)
    src = pq.read_table(version_dir / DESCRIPTORS_NAME).to_pydict()
    n, dim = len(src["keyframe_id"]), int(m.descriptor_dim)
    front = np.asarray(src["descriptor"], np.float32).reshape(n, dim)
    back = normalise(np.asarray(encoder.encode_depth(np.stack(back_depth_m)), np.float32))
    T_front = np.asarray(src["T_world_cam"], np.float64).reshape(n, 4, 4)
    T_back = T_front.copy()
    T_back[:, :3, :3] = R_YAW_180 @ T_front[:, :3, :3]
    desc = np.stack([front, back], axis=1).reshape(2 * n, dim)
    T = np.stack([T_front, T_back], axis=1).reshape(2 * n, 4, 4)
    twice = lambda key, dtype: np.repeat(np.asarray(src[key], dtype), 2)
    cols = {"keyframe_id": np.arange(2 * n, dtype=np.int64), "drive": list(twice("drive", object)),
            "keyframe_index": twice("keyframe_index", np.int32), "view_yaw_deg": np.tile(np.float32([0, 180]), n),
            "stamp_ns": twice("stamp_ns", np.int64), **pose_columns(T),
            "T_world_cam": pa.FixedSizeListArray.from_arrays(pa.array(T.reshape(-1)), 16),
            "descriptor": pa.FixedSizeListArray.from_arrays(pa.array(desc.reshape(-1)), dim)}
    spec = plan_index("flat", 2 * n, dim)

    def write(tmp: Path, version: str) -> None:
        pq.write_table(pa.table(cols, schema=descriptors_schema(dim)), tmp / DESCRIPTORS_NAME)
        save_index(build_index(spec, desc), tmp / INDEX_NAME)
        doc = {**m.to_dict(), "version": version, "keyframe_count": 2 * n, "view_yaws_deg": [0.0, 180.0],
               "index": spec_dict(spec), "fingerprint": m.fingerprint + "-back-views",
               "sha256": {DESCRIPTORS_NAME: sha256_file(tmp / DESCRIPTORS_NAME), INDEX_NAME: sha256_file(tmp / INDEX_NAME)}}
        (tmp / MANIFEST_NAME).write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")

    return publish_version(version_dir.parent, m.fingerprint + "-back-views", write).version
