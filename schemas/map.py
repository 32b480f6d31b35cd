"""The descriptor-map contract: ``<workspace>/maps/<name>/vNNNN/`` holding one file per drive, plus ``CURRENT``.

    vNNNN/manifest.json           MapManifest (written last inside the version's temp folder)
    vNNNN/rows-<drive>.parquet    the drive's rows (DESCRIPTORS_CONTRACT), ``keyframe_id`` = row in the file
    vNNNN/index.faiss             compact maps only: the trained PCA / IVF, holding no vectors
    vNNNN/codes-<drive>.parquet   compact maps only: the drive's rows reduced by that index (CODES_CONTRACT)
    CURRENT                       one line ``vNNNN``: the version readers use by default

Rows (faiss ids) are laid out drive by drive in the manifest's ``drives`` order: drive ``d``'s row ``i``
is map row ``sum(drive_rows[e] for e before d) + i``. A drive file depends on that drive alone (model,
shard set, render request), so a new version takes an unchanged drive's file from its parent as a hard
link (the same bytes, nothing written) and records the parent's sha256 for it; a flat index is built
from the drive files when the map is opened, a compact one from ``index.faiss`` and the code files.
Maps before 3.0 hold ``descriptors.parquet`` (all rows, ``keyframe_id`` = faiss id) and ``index.faiss``
(the whole index); they are read as before, and a version built from one writes the 3.0 layout.

A version folder is immutable: it appears under its final name only once complete (rename of a temp
folder), so a reader never sees a half version. The manifest names its files by bare file name only;
:func:`check_member_name` refuses anything that could point outside the version folder.

Since map 2.0 a row is one *view* of a keyframe: the depth image a camera at the keyframe's real camera
position would see when yawed by ``view_yaw_deg`` about the vehicle's up axis (0 = the real camera;
positive = counter-clockwise seen from above, i.e. turned to the left). ``x .. qw`` and ``T_world_cam`` are
that view's camera pose, so a match gives the heading directly.

Version history:
    modalink.map 1.0 -- first version.
    modalink.map 2.0 -- ``view_yaws_deg`` (the headings each keyframe is rendered at) and
        ``view_empty_fraction`` (drive -> yaw -> mean share of empty depth pixels) in the manifest.
    modalink.map 2.1 -- ``georef``: the map frame on WGS84 (ENU origin, yaw and translation fitted to the
        mapping drives' GNSS track, RMS residual), or ``{"georeferenced": false, "reason": ...}``;
        absent in 2.0 manifests (read as not georeferenced).
    modalink.map 2.2 -- incremental versions: ``parent_version`` (what CURRENT named when the build
        started), ``drive_reuse_keys`` (drive -> sha256 of model + shard set + render request: rows are
        copied while it is unchanged), ``reused_drives``, ``drive_added`` (drive -> version and time its
        rows were encoded), ``index_trained_by`` / ``index_trained_keyframes`` (the version whose
        descriptors trained the compact index's PCA / IVF, and the map size then). older maps read with
        these empty; a version built from one re-encodes every drive once.
    modalink.map 3.0 -- one rows file per drive (``drive_files``, ``drive_rows``), ``index.faiss`` only for
        compact maps and without vectors, one code file per drive (``code_files``); ``files`` names only
        ``index``. A 2.x reader cannot find the rows, hence the major version. 1.x and 2.x maps still read.
    modalink.map 3.1 -- ``view_jitter_deg``: each view's descriptor is pooled over depth images rendered
        that far to either side (stages/index/view_jitter.py); absent (0) in 3.0 manifests.
    modalink.map 3.2 -- ``content_sha256``: the manifest's own content hash (schemas.versioning.seal); a
        3.2 manifest whose content differs from it (a hand edit) is refused. 3.1 and older read unchecked.
    modalink.descriptors 1.0 -- first version.
    modalink.descriptors 2.0 -- one row per (keyframe, view): ``view_yaw_deg``; the pose columns are the
        view's camera pose. 1.x files read as one view at yaw 0.
    modalink.descriptors 2.1 -- a file of a 3.0 map holds one drive; ``keyframe_id`` is the row in the file.
    modalink.codes 1.0 -- first version: ``ivf_list`` (-1 without IVF) and ``vector`` (PCA-reduced, unit norm).
"""
from __future__ import annotations

import math
import re
from pathlib import PurePath
from dataclasses import asdict, dataclass, field
from typing import Any

import pyarrow as pa

from schemas.errors import InputError
from schemas.versioning import ContractVersion, check_seal, seal

MAP_CONTRACT = ContractVersion("modalink.map", 3, 2)
DESCRIPTORS_CONTRACT = ContractVersion("modalink.descriptors", 2, 1)
CODES_CONTRACT = ContractVersion("modalink.codes", 1, 0)

MANIFEST_NAME = "manifest.json"
DESCRIPTORS_NAME = "descriptors.parquet"
INDEX_NAME = "index.faiss"
CURRENT_NAME = "CURRENT"

VERSION_RE = re.compile(r"^v(\d{4})$")
_MEMBER_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,191}$")  # room for rows-<128-char drive>.parquet


def version_name(number: int) -> str:
    """``3 -> 'v0003'``."""
    return f"v{number:04d}"


def version_number(name: str, where: str) -> int:
    """``'v0003' -> 3``; anything else (paths, '..', other names) raises InputError."""
    m = VERSION_RE.match(name or "")
    if not m:
        raise InputError(f"{where}: {name!r} is not a map version (expected vNNNN, e.g. v0001)")
    return int(m.group(1))


def drive_file_name(drive: str) -> str:
    """The rows file of ``drive`` in a 3.0 map version."""
    return f"rows-{drive}.parquet"


def codes_file_name(drive: str) -> str:
    """The compact-index code file of ``drive`` in a 3.0 map version."""
    return f"codes-{drive}.parquet"


def check_member_name(name: str, where: str) -> str:
    """A file named by a manifest must be a bare name inside the version folder (no '/', no '..')."""
    if not isinstance(name, str) or not _MEMBER_RE.match(name) or name in (".", ".."):
        raise InputError(f"{where}: file name {name!r} in the manifest points outside the map folder; the map is corrupt or forged, rebuild it")
    return name


@dataclass(frozen=True)
class IndexSpec:
    """What the faiss index is: 'flat' exact inner product, or 'compact' PCA-whitened + flat/IVF/PQ."""

    kind: str  # 'flat' | 'compact'
    metric: str = "inner_product"
    input_dim: int = 0
    dim: int = 0  # dimension searched (input_dim for flat, PCA output for compact)
    factory: str = ""  # human-readable structure, e.g. 'PCAW256,L2norm,IVF1264,Flat'
    nlist: int = 0  # IVF lists (0 = no IVF)
    nprobe: int = 0
    pq_m: int = 0  # PQ sub-quantizers (0 = no PQ)
    pca_train_samples: int = 0
    eigen_power: float = 0.0
    whiten_reg: float = 0.0  # eigenvalue regularisation, relative to the mean kept eigenvalue

    def request(self) -> dict[str, Any]:
        """The part of the spec a user asks for (what the input fingerprint depends on)."""
        return {"kind": self.kind, "dim": self.dim if self.kind == "compact" else self.input_dim}


@dataclass
class MapManifest:
    """manifest.json of one map version."""

    name: str
    version: str
    created_utc: str
    model_name: str
    model_checksum: str  # sha256 of the model checkpoint
    model_config: dict[str, Any]
    preset: str
    descriptor_dim: int
    index: dict[str, Any]  # asdict(IndexSpec)
    keyframe_count: int
    drives: list[str]
    world_frame: str
    fov: dict[str, Any]  # FovConfig the shards were cut with; localize applies the same crop
    shard_sets: dict[str, Any]  # drive -> the shard-set manifest content (a copy; no outside paths)
    shard_set_sha256: dict[str, str]  # drive -> sha256 of the shard-set manifest bytes
    fingerprint: str  # sha256 over model checksum + shard-set hashes + index request
    # headings (deg about the vehicle's up axis, 0 = the real camera) each keyframe is rendered at
    view_yaws_deg: list[float] = field(default_factory=lambda: [0.0])
    # 3.1: each view's descriptor pooled over renders this far (deg) to either side; 0 = its own image only
    view_jitter_deg: float = 0.0
    # drive -> str(yaw) -> mean share of empty depth pixels of that view (a LiDAR that is not 360 deg)
    view_empty_fraction: dict[str, dict[str, float]] = field(default_factory=dict)
    # 2.1: the map frame on WGS84 (stages.index.georef.Georef.to_dict), or georeferenced false and why
    georef: dict[str, Any] = field(default_factory=dict)
    parent_version: str | None = None  # the version CURRENT named when this one's build started (2.2)
    drive_reuse_keys: dict[str, str] = field(default_factory=dict)  # drive -> reuse key of its rows (2.2)
    reused_drives: list[str] = field(default_factory=list)  # drives whose rows were copied from the parent (2.2)
    drive_added: dict[str, dict[str, str]] = field(default_factory=dict)  # drive -> {version, utc} encoded (2.2)
    index_trained_by: str = ""  # version whose descriptors trained the compact index ('' before 2.2)
    index_trained_keyframes: int = 0  # map rows when the index was trained (0 before 2.2)
    drive_files: dict[str, str] = field(default_factory=dict)  # drive -> its rows file (3.0; empty: descriptors.parquet)
    drive_rows: dict[str, int] = field(default_factory=dict)  # drive -> rows in its file (3.0)
    code_files: dict[str, str] = field(default_factory=dict)  # drive -> its compact-index code file (3.0, compact)
    files: dict[str, str] = field(default_factory=lambda: {"descriptors": DESCRIPTORS_NAME, "index": INDEX_NAME})
    sha256: dict[str, str] = field(default_factory=dict)  # file name -> sha256
    schema: str = MAP_CONTRACT.name
    schema_version: str = str(MAP_CONTRACT)
    content_sha256: str = ""  # 3.2: the seal over everything else (set by to_dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict, sealed (``content_sha256`` over the rest)."""
        return seal(asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str) -> "MapManifest":
        """Validate and build a manifest read from ``where``.

        Raises:
            InputError: not a map manifest, missing keys, or file names outside the folder.
            SchemaVersionError: a newer major version.
        """
        if not isinstance(data, dict) or data.get("schema") != MAP_CONTRACT.name:
            raise InputError(f"{where}: not a modalink map manifest; rebuild the map with `modalink build-map`")
        if MAP_CONTRACT.check(data.get("schema_version", ""), where) >= (3, 2):
            name = PurePath(where).parent.parent.name or "MAP"  # <workspace>/maps/<name>/vNNNN/manifest.json
            drives = data.get("drives")
            drives = ",".join(drives) if isinstance(drives, list) and all(isinstance(d, str) for d in drives) else "DRIVES"
            check_seal(data, where, f"rebuild the map: `modalink build-map --name {name} --drives {drives} --rebuild`")
        known = {f for f in cls.__dataclass_fields__}
        missing = [k for k in ("name", "version", "model_checksum", "descriptor_dim", "index", "keyframe_count", "files") if k not in data]
        if missing:
            raise InputError(f"{where}: map manifest lacks {', '.join(missing)}; rebuild the map with `modalink build-map`")
        m = cls(**{k: v for k, v in data.items() if k in known})
        _check_values(m, where)
        version_number(m.version, where)
        if not isinstance(m.files, dict):
            raise InputError(f"{where}: 'files' must be a table of file names; rebuild the map")
        for table in (m.files, m.drive_files, m.code_files, m.drive_rows, m.sha256):
            if not isinstance(table, dict):
                raise InputError(f"{where}: file tables must be tables of names; rebuild the map")
        for name in [*m.files.values(), *m.drive_files.values(), *m.code_files.values(), *m.sha256.keys()]:
            check_member_name(name, where)
        return m


def _real(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# the georef's numbers (stages.index.georef.Georef); a map of an older contract is not sealed, so a value of
# the wrong type would reach the code that uses it
_GEOREF_REALS = ("origin_lat_deg", "origin_lon_deg", "origin_alt_m", "yaw_deg", "rms_m", "max_m")


def _check_values(m: "MapManifest", where: str) -> None:
    """Each value the readers use has its type (and the descriptor size agrees with the index's); InputError."""
    def refuse(what: str) -> None:
        raise InputError(f"{where}: {what}; the manifest is damaged, rebuild the map with `modalink build-map --rebuild`")

    for f in ("name", "version", "model_checksum", "model_name", "world_frame", "fingerprint"):
        if not isinstance(getattr(m, f), str):
            refuse(f"{f} is {type(getattr(m, f)).__name__}, not text")
    for f, least in (("descriptor_dim", 1), ("keyframe_count", 0)):
        v = getattr(m, f)
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= least):
            refuse(f"{f} {v!r} is not a whole number >= {least}")
    for f in ("model_config", "index", "fov", "shard_sets", "shard_set_sha256", "georef", "view_empty_fraction",
              "drive_reuse_keys", "drive_added"):
        if not isinstance(getattr(m, f), dict):
            refuse(f"{f} is {type(getattr(m, f)).__name__}, not a table")
    if not (isinstance(m.drives, list) and all(isinstance(d, str) for d in m.drives)):
        refuse("drives is not a list of drive names")
    if not (isinstance(m.view_yaws_deg, list) and m.view_yaws_deg and all(_real(y) for y in m.view_yaws_deg)):
        refuse(f"view_yaws_deg {m.view_yaws_deg!r} is not a list of angles")
    if not _real(m.view_jitter_deg):
        refuse(f"view_jitter_deg {m.view_jitter_deg!r} is not an angle")
    if not isinstance(m.index.get("kind"), str):
        refuse("index has no kind")
    for f in ("input_dim", "dim"):
        v = m.index.get(f, 0)
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
            refuse(f"index {f} {v!r} is not a whole number")
    if m.index.get("input_dim") and m.index["input_dim"] != m.descriptor_dim:
        refuse(f"index input_dim {m.index['input_dim']} is not descriptor_dim {m.descriptor_dim}")
    if m.georef.get("georeferenced"):
        for f in _GEOREF_REALS:
            if f in m.georef and not _real(m.georef[f]):
                refuse(f"georef {f} {m.georef[f]!r} is not a finite number")
        t = m.georef.get("t_enu_map_m", [0.0, 0.0, 0.0])
        if not (isinstance(t, list) and len(t) == 3 and all(_real(x) for x in t)):
            refuse(f"georef t_enu_map_m {t!r} is not three finite numbers")


def descriptors_schema(dim: int) -> pa.Schema:
    """Arrow schema of descriptors.parquet for ``dim``-D float32 descriptors (L2-normalised)."""
    f64 = pa.float64()
    return pa.schema(
        [
            pa.field("keyframe_id", pa.int64(), nullable=False),  # row = faiss id (one id per view since 2.0)
            pa.field("drive", pa.string(), nullable=False),
            pa.field("keyframe_index", pa.int32(), nullable=False),
            pa.field("view_yaw_deg", pa.float32(), nullable=False),  # 0 = the real camera's heading
            pa.field("stamp_ns", pa.int64(), nullable=False),
            *[pa.field(c, f64, nullable=False) for c in ("x", "y", "z", "qx", "qy", "qz", "qw")],  # the view's T_world_cam
            pa.field("T_world_cam", pa.list_(f64, 16), nullable=False),
            pa.field("descriptor", pa.list_(pa.float32(), dim), nullable=False),
        ],
        metadata={**DESCRIPTORS_CONTRACT.metadata(), b"modalink.descriptor_dim": str(dim).encode()},
    )


def codes_schema(dim: int) -> pa.Schema:
    """Arrow schema of a compact map's code file: one drive's rows as the trained index reduces them."""
    return pa.schema(
        [
            pa.field("ivf_list", pa.int64(), nullable=False),  # the row's IVF list (-1: the index has no IVF)
            pa.field("vector", pa.list_(pa.float32(), dim), nullable=False),  # PCA-reduced, L2-normalised
        ],
        metadata={**CODES_CONTRACT.metadata(), b"modalink.code_dim": str(dim).encode()},
    )
