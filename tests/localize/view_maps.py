"""Two-view test maps: a one-view map built by `build-map`, republished through the map store with a
180 deg view per keyframe whose depth image is given (what the car would see looking backwards)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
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
from stages.index.layout import read_rows
from schemas.versioning import seal
from stages.index.store import publish_version, read_manifest
from stages.io.atomic import sha256_file

R_YAW_180 = np.diag([-1.0, -1.0, 1.0])  # a half turn about the world's (= the vehicle's) up axis


def add_back_views(version_dir: Path, encoder, back_depth_m: list[np.ndarray] | None,
                   empty_fraction: dict[str, dict[str, float]] | None = None, tag: str = "back-views") -> str:
    """Publish the next version of ``version_dir``'s map with a 180 deg view per keyframe (rows keyframe-major).

    ``back_depth_m`` None: publish the real-camera rows alone (a one-view map). ``back_depth_m[i]`` is the depth image of the i-th row's keyframe seen backwards; that view's pose is
    the real camera's, turned 180 deg about the up axis. Only the source's real-camera rows (yaw 0) are
    kept. ``empty_fraction``: the manifest's ``view_empty_fraction``. Returns the new version's name.
    """
    version_dir = Path(version_dir)
    m = read_manifest(version_dir)
    table = read_rows(version_dir, m)
    if "view_yaw_deg" in table.column_names:
        table = table.filter(pc.equal(table.column("view_yaw_deg"), 0.0))
    src = table.to_pydict()
    n, dim = len(src["keyframe_id"]), int(m.descriptor_dim)
    front = np.asarray(src["descriptor"], np.float32).reshape(n, dim)
    T_front = np.asarray(src["T_world_cam"], np.float64).reshape(n, 4, 4)
    yaws = [0.0] if back_depth_m is None else [0.0, 180.0]
    if back_depth_m is None:
        desc, T = front, T_front
    else:
        back = normalise(np.asarray(encoder.encode_depth(np.stack(back_depth_m)), np.float32))
        T_back = T_front.copy()
        T_back[:, :3, :3] = R_YAW_180 @ T_front[:, :3, :3]
        desc = np.stack([front, back], axis=1).reshape(2 * n, dim)
        T = np.stack([T_front, T_back], axis=1).reshape(2 * n, 4, 4)
    v = len(yaws)
    rows = v * n

    def per_view(key, dtype):
        return np.repeat(np.asarray(src[key], dtype), v)

    cols = {"keyframe_id": np.arange(rows, dtype=np.int64), "drive": list(per_view("drive", object)),
            "keyframe_index": per_view("keyframe_index", np.int32), "view_yaw_deg": np.tile(np.float32(yaws), n),
            "stamp_ns": per_view("stamp_ns", np.int64), **pose_columns(T),
            "T_world_cam": pa.FixedSizeListArray.from_arrays(pa.array(T.reshape(-1)), 16),
            "descriptor": pa.FixedSizeListArray.from_arrays(pa.array(desc.reshape(-1)), dim)}
    spec = plan_index("flat", rows, dim)

    def write(tmp: Path, version: str) -> None:
        pq.write_table(pa.table(cols, schema=descriptors_schema(dim)), tmp / DESCRIPTORS_NAME)
        save_index(build_index(spec, desc), tmp / INDEX_NAME)
        doc = {**m.to_dict(), "version": version, "keyframe_count": rows, "view_yaws_deg": yaws,
               "index": spec_dict(spec), "fingerprint": f"{m.fingerprint}-{tag}",
               "view_empty_fraction": empty_fraction or {},
               # the pre-3.0 layout (one descriptors file, the whole index): localize reads both layouts
               "drive_files": {}, "drive_rows": {}, "code_files": {},
               "files": {"descriptors": DESCRIPTORS_NAME, "index": INDEX_NAME},
               "sha256": {DESCRIPTORS_NAME: sha256_file(tmp / DESCRIPTORS_NAME), INDEX_NAME: sha256_file(tmp / INDEX_NAME)}}
        (tmp / MANIFEST_NAME).write_text(json.dumps(seal(doc), indent=2, sort_keys=True) + "\n")

    return publish_version(version_dir.parent, f"{m.fingerprint}-{tag}", write).version
