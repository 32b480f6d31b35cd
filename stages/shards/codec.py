"""Pixel codecs for shard cells (PNG via cv2) and matrix flattening."""
from __future__ import annotations

import zlib

import cv2
import numpy as np

from schemas.errors import InputError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# One fixed PNG row filter per kind of image instead of libpng's per-row adaptive choice, which tries
# every filter on every row and was ~85% of the encoding time. The filters that the Parquet column's
# zstd then compresses best (measured on KITTI 0013 and simulated 800x128 crops): "sub" for camera
# images, "up" for uint16 depth, none for the mask. Same pixels; cells within 3% of the adaptive size.
# An OpenCV without the IMWRITE_PNG_FILTER option (older releases) keeps the adaptive choice: same pixels.
_HAS_PNG_FILTER = hasattr(cv2, "IMWRITE_PNG_FILTER")
_PNG_FILTER_RGB = getattr(cv2, "IMWRITE_PNG_FILTER_SUB", 16)
_PNG_FILTER_U16 = getattr(cv2, "IMWRITE_PNG_FILTER_UP", 32)
_PNG_FILTER_U8 = getattr(cv2, "IMWRITE_PNG_FILTER_NONE", 8)


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an (H,W) uint8/uint16 or (H,W,3) uint8 RGB image (stored as RGB, not BGR)."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)  # cv2 writes BGR; PNG then holds RGB
        png_filter = _PNG_FILTER_RGB
    else:
        png_filter = _PNG_FILTER_U16 if image.dtype == np.uint16 else _PNG_FILTER_U8
    # Level 0 (stored): 3-4x faster than deflate, and the Parquet column's zstd then compresses the cell
    # smaller than deflate level 1 would (measured on KITTI crops).
    params = [cv2.IMWRITE_PNG_COMPRESSION, 0] + ([cv2.IMWRITE_PNG_FILTER, png_filter] if _HAS_PNG_FILTER else [])
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image), params)
    if not ok:  # pragma: no cover - cv2 failing on a valid array
        raise InputError("could not PNG-encode an image for the shard")
    return buf.tobytes()


def png_problem(data: bytes) -> str | None:
    """What is wrong with a PNG's framing (signature, chunk lengths, chunk CRCs), or None when intact.

    Checked before decoding so a flipped bit gives one clear line instead of a libpng message on stderr.
    """
    buf = memoryview(data)
    if bytes(buf[:8]) != _PNG_SIGNATURE:
        return "not a PNG (bad signature)"
    pos = 8
    while pos + 12 <= len(buf):
        length = int.from_bytes(buf[pos:pos + 4], "big")
        end = pos + 12 + length
        if end > len(buf):
            return f"chunk at byte {pos} runs past the end"
        crc = int.from_bytes(buf[end - 4:end], "big")
        if zlib.crc32(buf[pos + 4:end - 4]) != crc:
            return f"CRC mismatch in the {bytes(buf[pos + 4:pos + 8]).decode('latin-1')!r} chunk at byte {pos}"
        if bytes(buf[pos + 4:pos + 8]) == b"IEND":
            return None
        pos = end
    return "truncated (no IEND chunk)"


def decode_png(data: bytes, color: bool = False) -> np.ndarray:
    """Decode a shard PNG cell; RGB order for colour images, dtype preserved for depth."""
    problem = png_problem(data)
    if problem is not None:
        raise InputError(f"a shard PNG cell is corrupt ({problem}); re-run ingest for this drive")
    flag = cv2.IMREAD_COLOR if color else cv2.IMREAD_UNCHANGED
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if img is None:
        raise InputError("a shard PNG cell does not decode; the shard is corrupt, re-run ingest")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if color else img


def depth_to_u16(depth_m: np.ndarray, scale_m: float) -> np.ndarray:
    """Metres -> uint16 in units of ``scale_m`` (0 stays 0 = empty), clipped to the uint16 range."""
    q = np.rint(np.nan_to_num(depth_m, nan=0.0) / scale_m)
    return np.clip(q, 0, 65535).astype(np.uint16)


def flat(m: np.ndarray) -> list[float]:
    """Row-major list of a matrix, for a fixed-size list column."""
    return [float(v) for v in np.asarray(m, dtype=np.float64).reshape(-1)]


def encode_scan(xyz: np.ndarray, range_unit_m: float) -> bytes:
    """(N, 3) points -> three uint16 planes (azimuth, elevation, range), each delta-coded mod 2**16.

    Azimuth ``atan2(y, x)`` in steps of 2 pi / 65536 (0.0055 deg), elevation in steps of (pi / 2) / 32767
    (0.0027 deg, two's complement), range in ``range_unit_m``: angles this fine keep every point in its
    pixel when a view is rendered from the decoded scan (see schemas/shard.py).
    """
    p = np.asarray(xyz).reshape(-1, 3)
    # One float64 column at a time (no (N, 3) temporaries); the same values as the row-wise formulas.
    x, y, z = (np.asarray(p[:, i], dtype=np.float64) for i in range(3))
    r2 = x * x
    r2 += y * y
    r2 += z * z
    rng = np.sqrt(r2)
    q_rng = np.rint(rng / range_unit_m)
    if q_rng.size and q_rng.max() > 65535:
        raise InputError(f"a scan point lies {rng.max():.1f} m away, beyond {65535 * range_unit_m:.1f} m of the scan encoding; "
                         "lower fov.max_depth_m or re-ingest")
    az = np.arctan2(y, x)
    az *= 32768 / np.pi
    el = np.arctan2(z, np.hypot(x, y))
    el *= 32767 / (np.pi / 2)
    planes = np.empty((3, len(x)), dtype=np.uint16)
    # int64 -> uint16 keeps the low 16 bits: the value mod 2**16, two's complement for negative angles.
    planes[0] = np.rint(az, out=az).astype(np.int64)
    planes[1] = np.rint(el, out=el).astype(np.int64)
    planes[2] = q_rng.astype(np.int64)
    # Differences wrap around in uint16; the cumulative sum in decode_scan wraps back exactly.
    deltas = np.empty_like(planes)
    deltas[:, :1] = planes[:, :1]
    np.subtract(planes[:, 1:], planes[:, :-1], out=deltas[:, 1:])
    return deltas.astype("<u2", copy=False).tobytes()


def decode_scan(data: bytes, range_unit_m: float) -> np.ndarray:
    """Inverse of :func:`encode_scan`: (N, 3) float32 points in metres (LiDAR frame)."""
    deltas = np.frombuffer(data, dtype="<u2")
    if deltas.size % 3:
        raise InputError("a shard scan cell has a length that is not 3 planes of uint16; the shard is corrupt, re-run ingest")
    planes = np.cumsum(deltas.reshape(3, -1), axis=1, dtype=np.uint16)
    az = planes[0].view(np.int16).astype(np.float64) * (np.pi / 32768)
    el = planes[1].view(np.int16).astype(np.float64) * ((np.pi / 2) / 32767)
    rng = planes[2].astype(np.float64) * range_unit_m
    flat = rng * np.cos(el)
    return np.stack([flat * np.cos(az), flat * np.sin(az), rng * np.sin(el)], axis=1).astype(np.float32)
