"""Depth maps in and out: uint16 PNG codes (depth x scale), .npy, PFM, EXR; inverse depth <-> depth;
a prediction file by its name; nearest-neighbour resizing. Depth in metres, 0 = invalid; inverse
depth in 1/m."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .. import native
from ..atomic import atomic_path
from ..errors import file_error, one_line
from .exr import read_exr
from .files import read_file_bytes
from .images import decode_image, write_png

DEPTH_PNG_MAX = 65535


def depth_to_uint16(depth_m_hw: np.ndarray, scale: float = 5000.0) -> tuple[np.ndarray, int]:
    """Depth (m) -> (uint16 round(depth * scale), count of valid depths that did not fit).

    Invalid depths (0, negative, NaN, inf) become 0; valid depths whose code would be 0 or above
    65535 also become 0 (= invalid) and are counted.
    """
    depth = np.asarray(depth_m_hw)
    kernels = native.kernels()
    if kernels is not None and depth.dtype == np.float32:  # one pass (float32 depth: the same float64 product)
        depth = np.ascontiguousarray(depth)
        code = np.empty(depth.shape, np.uint16)
        return code, kernels.depth_codes(depth, code, depth.size, float(scale))
    depth = depth.astype(np.float64, copy=False)
    with np.errstate(invalid="ignore", over="ignore"):  # whole-array passes: fast on 12-megapixel maps
        code = np.rint(depth * scale)
        valid = (depth > 0) & np.isfinite(depth)
        fits = (code >= 1) & (code <= DEPTH_PNG_MAX)
    n_unfit = int(np.count_nonzero(valid & ~fits))
    return np.where(valid & fits, code, 0.0).astype(np.uint16), n_unfit


def write_depth_png(path: str | Path, depth_m_hw: np.ndarray, scale: float = 5000.0) -> int:
    """Write depth (m) as a uint16 PNG of round(depth * scale), atomically; returns the number of
    valid depths that did not fit in uint16 and were written as 0 (invalid)."""
    code, n_unfit = depth_to_uint16(depth_m_hw, scale)
    write_png(path, code)
    return n_unfit


def read_depth_png(path: str | Path, scale: float, invalid_values: Sequence[int] = (0,)) -> np.ndarray:
    """uint16 single-channel PNG -> float32 depth in metres (code / scale); `invalid_values` -> 0."""
    path = Path(path)
    image = decode_image(path)
    if image.dtype != np.uint16 or image.ndim != 2:
        kind = f"{image.dtype.itemsize * 8}-bit, {1 if image.ndim == 2 else image.shape[2]} channel(s)"
        raise file_error(path, f"a depth PNG must be 16-bit single-channel, this one is {kind}")
    invalid = np.isin(image, np.asarray(invalid_values, dtype=np.int64))
    depth = image.astype(np.float32) / np.float32(scale)
    depth[invalid] = 0.0
    return depth


def _clean_depth(depth: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth, dtype=np.float32).copy()
    depth[~(np.isfinite(depth) & (depth > 0))] = 0.0
    return depth


def read_npy(path: str | Path) -> np.ndarray:
    """.npy holding a numeric H x W (or H x W x 1) array -> float32 H x W (no pickles loaded)."""
    path = Path(path)
    read_file_bytes(path)
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise file_error(path, f"not a readable .npy array ({one_line(e)})") from None
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim != 2 or not np.issubdtype(array.dtype, np.number):
        raise file_error(path, f"expected a numeric H x W array, got {array.dtype} {array.shape}")
    return array.astype(np.float32)


def read_pfm(path: str | Path) -> np.ndarray:
    """Portable float map (`Pf` one channel, little- or big-endian) -> float32 H x W, top row first
    (PFM stores rows bottom to top). Values as stored: Middlebury's `inf` (unknown) stays inf."""
    path = Path(path)
    data = read_file_bytes(path)
    parts = data.split(maxsplit=4)  # "Pf", width, height, scale, then the raster after one whitespace byte
    if len(parts) < 5 or parts[0] not in (b"Pf", b"PF"):
        raise file_error(path, "not a PFM file (expected a 'Pf' header)")
    if parts[0] == b"PF":
        raise file_error(path, "is a 3-channel PFM; expected one channel (Pf)")
    try:
        width, height, scale = int(parts[1]), int(parts[2]), float(parts[3])
    except ValueError:
        raise file_error(path, "bad PFM header (width, height and scale must be numbers)") from None
    if width < 1 or height < 1 or scale == 0:
        raise file_error(path, f"bad PFM header (size {width}x{height}, scale {scale})")
    header_len = len(data) - len(parts[4])
    raster = data[header_len:]
    if len(raster) < 4 * width * height:
        raise file_error(path, f"PFM raster is cut off ({len(raster)} bytes for {width}x{height} floats)")
    dtype = "<f4" if scale < 0 else ">f4"
    array = np.frombuffer(raster[:4 * width * height], dtype=dtype).reshape(height, width)
    return np.ascontiguousarray(array[::-1]).astype(np.float32)


def write_npy(path: str | Path, array: np.ndarray) -> None:
    """Write an array as .npy, atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, np.asarray(array), allow_pickle=False)


def read_depth(path: str | Path, scale: float = 5000.0, invalid_values: Sequence[int] = (0,)) -> np.ndarray:
    """Depth file (.png uint16 / scale, .exr, .npy; metres) -> float32 H x W, invalid -> 0."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".png":
        return read_depth_png(path, scale, invalid_values)
    if ext == ".exr":
        return _clean_depth(read_exr(path))
    if ext == ".npy":
        return _clean_depth(read_npy(path))
    raise file_error(path, "unsupported depth file type (expected .png, .exr or .npy)")


def inverse_to_depth(inv_depth_hw: np.ndarray) -> np.ndarray:
    """Inverse depth (1/m) -> depth (m); non-positive or non-finite inverse depth -> 0 (invalid)."""
    inv = np.asarray(inv_depth_hw, dtype=np.float32)
    depth = np.zeros(inv.shape, dtype=np.float32)
    if (kernels := native.kernels()) is not None:  # one pass
        kernels.inverse_to_depth(np.ascontiguousarray(inv), depth, inv.size)
        return depth
    valid = np.isfinite(inv) & (inv > 0)
    with np.errstate(over="ignore"):  # 1 / a subnormal: inf, cleaned to 0
        depth[valid] = 1.0 / inv[valid]
    return _clean_depth(depth)


def prediction_kind(path: str | Path) -> str | None:
    """'invdepth' for *.invdepth.(exr|npy), 'depth' for *.depth.(png|exr|npy), else None."""
    name = Path(path).name.lower()
    if name.endswith((".invdepth.exr", ".invdepth.npy")):
        return "invdepth"
    if name.endswith((".depth.png", ".depth.exr", ".depth.npy")):
        return "depth"
    return None


def read_prediction(path: str | Path, kind: str = "auto", scale: float = 5000.0) -> np.ndarray:
    """Predicted depth or inverse depth file -> float32 depth (m), invalid -> 0.

    kind "auto" decides by name (`*.invdepth.exr` inverse depth, `*.depth.png|exr|npy` depth);
    "invdepth" reads an EXR/.npy of 1/m; "depth" reads as `read_depth` (PNG codes / `scale`).
    """
    path = Path(path)
    if kind == "auto":
        kind = prediction_kind(path) or ""
        if not kind:
            raise file_error(path, "cannot tell depth from inverse depth by the name "
                             "(*.invdepth.exr or *.depth.png/.exr); give the prediction kind")
    if kind == "invdepth":
        ext = path.suffix.lower()
        if ext not in (".exr", ".npy"):
            raise file_error(path, "inverse depth must be an .exr or .npy file")
        return inverse_to_depth(read_exr(path) if ext == ".exr" else read_npy(path))
    if kind == "depth":
        return read_depth(path, scale)
    raise ValueError(f"unknown prediction kind {kind!r}")


def resize_nearest(array_hw: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resize by pixel centres: dst (i, j) takes src (floor((i+.5)*H/h), ...)."""
    src_h, src_w = array_hw.shape[:2]
    rows = np.minimum(((np.arange(height) + 0.5) * src_h / height).astype(np.int64), src_h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * src_w / width).astype(np.int64), src_w - 1)
    return array_hw[rows[:, None], cols[None, :]]
