"""Files in and out: colour images, EXR, 16-bit depth PNG, .npy depth, previews, PLY point clouds.

Every write goes to a hidden temporary file in the output's folder (`.NAME.XXXX.tmp`) and is renamed
over the output with `os.replace` only once complete, so a crash or kill never leaves a partial file.
Read errors and write errors are `MvdepthError`s naming the file. Depth is in metres with 0 = invalid;
inverse depth in 1/m. Images are RGB uint8 H x W x 3. EXR is read through the OpenEXR package (3.x
API; OpenCV 5 from PyPI has no EXR codec) and written by `exr_bytes`, byte for byte what that
library writes for one uncompressed float channel, ~20x faster.
"""
from __future__ import annotations

import contextlib
import os
import struct
import tempfile
import warnings
import zlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
import OpenEXR

from . import native
from .errors import MvdepthError, MvdepthWarning, file_error
from .image_header import header_from_bytes

DEPTH_PNG_MAX = 65535
_UMASK = os.umask(0o022)
os.umask(_UMASK)
FILE_MODE = 0o666 & ~_UMASK  # what open() gives a new file; mkstemp (and safetensors) give 0600


class ConversionWarning(MvdepthWarning):
    """An input was converted to what the tool expects (16-bit to 8-bit, greyscale to RGB)."""


@contextlib.contextmanager
def _staged(path: Path, keep_open: bool) -> Iterator[tuple[Path, int | None]]:
    """A temporary file beside `path` -> (its path, its open descriptor if keep_open); renamed to
    `path` on success, removed on any error, which becomes one `MvdepthError` naming `path`."""
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise file_error(path, f"cannot write: {e.strerror or e}") from None
    tmp = Path(tmp_name)
    try:
        if not keep_open:
            os.close(fd)
        yield tmp, (fd if keep_open else None)
        if keep_open:
            os.fchmod(fd, FILE_MODE)  # mkstemp makes 0600; outputs get the usual permissions
            os.close(fd)
            keep_open = False
        else:
            os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException as e:
        if keep_open:
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, MvdepthError) or not isinstance(e, Exception):
            raise
        detail = e.strerror if isinstance(e, OSError) and e.strerror else _one_line(e)
        raise file_error(path, f"cannot write: {detail}") from e


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it to `path` on success, remove it on any error.

    Failures (OS errors such as a full disk or a read-only folder, encoder errors) become one
    `MvdepthError` naming `path`.
    """
    with _staged(Path(path), keep_open=False) as (tmp, _):
        yield tmp


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _one_line(e: BaseException) -> str:
    """A library's exception text on one line (some span several)."""
    return " ".join(str(e).split()) or type(e).__name__


def write_bytes(path: str | Path, data: bytes | Callable[[], bytes]) -> None:
    """Write `data` (or what the callable returns: its errors name `path` too) to `path` atomically,
    through the temporary file's own descriptor (a third of `atomic_path`'s system-call time)."""
    with _staged(Path(path), keep_open=True) as (_, fd):
        _write_all(fd, data() if callable(data) else data)


def write_text(path: str | Path, text: str) -> None:
    """Write UTF-8 `text` to `path` atomically."""
    write_bytes(path, text.encode("utf-8"))


def _encode(ext: str, image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(ext, image)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {image.dtype} {image.shape} image as {ext}")
    return buf.tobytes()


def _read_file_bytes(path: Path) -> bytes:
    if not path.exists():
        raise file_error(path, "file not found")
    if path.is_dir():
        raise file_error(path, "is a folder, expected a file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise file_error(path, f"cannot read: {e.strerror or e}") from None
    if not data:
        raise file_error(path, "file is empty")
    return data


EXIF_ORIENTATIONS = {2: "mirrored", 3: "rotated 180 degrees", 4: "flipped upside down",
                     5: "mirrored and rotated 90 degrees", 6: "rotated 90 degrees clockwise",
                     7: "mirrored and rotated 90 degrees clockwise", 8: "rotated 90 degrees counter-clockwise"}


def _decode_image(path: Path) -> np.ndarray:
    """Decode any OpenCV-readable image unchanged (bit depth, channels; BGR order; no EXIF rotation)."""
    data = _read_file_bytes(path)
    # The header check refuses cut-off files (libjpeg pads a cut-off JPEG with grey and only prints
    # a warning) and images too large to decode, with the same rules as a sequence's preflight.
    header = header_from_bytes(path, data)
    if header is not None and header.orientation != 1:
        warnings.warn(f"{path}: its EXIF orientation ({header.orientation}: {EXIF_ORIENTATIONS[header.orientation]} for "
                      f"display) is ignored: the image is used as stored, {header.width}x{header.height}, and the "
                      "intrinsics must describe it so", ConversionWarning, stacklevel=3)
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise file_error(path, f"not a readable image ({_one_line(e)[:160]})") from None
    if image is None or image.size == 0:
        raise file_error(path, "not a readable image (corrupt, truncated or not an image file)")
    return image


def read_rgb(path: str | Path) -> np.ndarray:
    """Colour image -> uint8 H x W x 3 RGB. 16-bit is scaled to 8-bit and greyscale replicated to
    three channels (each with a `ConversionWarning`); alpha is dropped."""
    path = Path(path)
    image = _decode_image(path)
    if image.dtype == np.uint16:
        warnings.warn(f"{path}: converted 16-bit to 8-bit", ConversionWarning, stacklevel=2)
        image = np.round(image / 257.0).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise file_error(path, f"unsupported pixel type {image.dtype} for a colour image")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        warnings.warn(f"{path}: greyscale image replicated to 3 channels", ConversionWarning, stacklevel=2)
        return np.ascontiguousarray(np.repeat(image[:, :, None], 3, axis=2))
    if image.shape[2] == 4:
        image = image[:, :, :3]
    if image.shape[2] != 3:
        raise file_error(path, f"unsupported image with {image.shape[2]} channels")
    return np.ascontiguousarray(image[:, :, ::-1])


def _write_png(path: str | Path, image: np.ndarray) -> None:
    """Write an image in OpenCV's layout (BGR colour, or one channel) as PNG, atomically."""
    write_bytes(path, lambda: _encode(".png", image))


def write_png_rgb(path: str | Path, rgb: np.ndarray) -> None:
    """Write uint8 H x W x 3 RGB as PNG, atomically."""
    rgb = np.asarray(rgb, dtype=np.uint8)
    _write_png(path, np.ascontiguousarray(rgb[:, :, ::-1]))


def _exr_attribute(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def exr_bytes(array_hw: np.ndarray, channel: str = "Y") -> bytes:
    """One float32 H x W channel as an uncompressed scanline OpenEXR file (version 2, single part).

    Byte for byte what the OpenEXR library writes for it (tested), in one numpy pass instead of
    ~1 ms of library calls per 320x256 frame: the header (attributes in name order), the table of
    line offsets, then per line its y, its byte count and its W little-endian floats.
    """
    pixels = np.ascontiguousarray(np.asarray(array_hw, dtype="<f4"))
    if pixels.ndim != 2:
        raise ValueError(f"write_exr expects H x W, got shape {pixels.shape}")
    h, w = pixels.shape
    if h == 0 or w == 0:
        raise ValueError(f"write_exr cannot write an empty {w}x{h} image")
    window = struct.pack("<iiii", 0, 0, w - 1, h - 1)
    header = b"".join([
        b"v/1\x01", struct.pack("<i", 2),  # magic number; version 2, no flags: one scanline part
        _exr_attribute("channels", "chlist", channel.encode() + b"\0" + struct.pack("<iB3xii", 2, 0, 1, 1) + b"\0"),
        _exr_attribute("compression", "compression", b"\0"),  # NO_COMPRESSION: one line per chunk
        _exr_attribute("dataWindow", "box2i", window),
        _exr_attribute("displayWindow", "box2i", window),
        _exr_attribute("lineOrder", "lineOrder", b"\0"),  # increasing y
        _exr_attribute("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
        _exr_attribute("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
        _exr_attribute("screenWindowWidth", "float", struct.pack("<f", 1.0)),
        _exr_attribute("type", "string", b"scanlineimage"),
        b"\0",
    ])
    first = len(header) + 8 * h
    offsets = first + (8 + 4 * w) * np.arange(h, dtype="<u8")
    lines = np.empty((h, 2 + w), dtype="<i4")
    lines[:, 0] = np.arange(h)
    lines[:, 1] = 4 * w
    lines[:, 2:] = pixels.view("<i4")
    return header + offsets.tobytes() + lines.tobytes()


def write_exr(path: str | Path, array_hw: np.ndarray, channel: str = "Y") -> None:
    """Write one float32 H x W channel (uncompressed scanline EXR, `exr_bytes`), atomically.

    Uncompressed on purpose: ZIP shrank predicted inverse depth by ~3 % (float mantissas are noise
    to it) and took ~12 ms per 540x360 frame against ~3 ms.
    """
    write_bytes(path, exr_bytes(array_hw, channel))


def read_exr(path: str | Path, channel: str | None = None) -> np.ndarray:
    """EXR -> float32 H x W: `channel` if given, else Y, else R (of RGB), else the first channel."""
    path = Path(path)
    _read_file_bytes(path)  # clear errors for missing / empty files
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            channels = {name: ch.pixels for name, ch in exr.channels().items()}
    except Exception as e:  # OpenEXR raises RuntimeError/ValueError with its own wording
        raise file_error(path, f"not a readable EXR file ({_one_line(e)})") from None
    if not channels:
        raise file_error(path, "EXR file has no channels")
    if channel is not None and channel not in channels:
        raise file_error(path, f"EXR file has no channel {channel!r} (has {', '.join(channels)})")
    name = channel or next((c for c in ("Y", "R") if c in channels), next(iter(channels)))
    pixels = np.asarray(channels[name])
    if pixels.ndim != 2:
        raise file_error(path, f"EXR channel {name!r} is not a single H x W plane")
    return pixels.astype(np.float32)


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
    _write_png(path, code)
    return n_unfit


def read_depth_png(path: str | Path, scale: float, invalid_values: Sequence[int] = (0,)) -> np.ndarray:
    """uint16 single-channel PNG -> float32 depth in metres (code / scale); `invalid_values` -> 0."""
    path = Path(path)
    image = _decode_image(path)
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
    _read_file_bytes(path)
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise file_error(path, f"not a readable .npy array ({_one_line(e)})") from None
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim != 2 or not np.issubdtype(array.dtype, np.number):
        raise file_error(path, f"expected a numeric H x W array, got {array.dtype} {array.shape}")
    return array.astype(np.float32)


def read_pfm(path: str | Path) -> np.ndarray:
    """Portable float map (`Pf` one channel, little- or big-endian) -> float32 H x W, top row first
    (PFM stores rows bottom to top). Values as stored: Middlebury's `inf` (unknown) stays inf."""
    path = Path(path)
    data = _read_file_bytes(path)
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


def colorize(values_hw: np.ndarray, vmin: float, vmax: float, cmap: int = cv2.COLORMAP_TURBO,
             valid: np.ndarray | None = None) -> np.ndarray:
    """Map values linearly from [vmin, vmax] through an OpenCV colour map (256 levels) -> uint8
    H x W x 3 RGB; non-finite pixels (and pixels outside `valid`, if given) are black."""
    values = np.asarray(values_hw, dtype=np.float64)
    ok = np.isfinite(values) if valid is None else (np.isfinite(values) & valid)
    span = max(float(vmax) - float(vmin), 1e-12)
    unit = np.where(ok, values, vmin)  # then in place: (unit - vmin) / span, clipped to [0, 1], x 255, rounded
    unit -= vmin
    unit /= span
    np.clip(unit, 0.0, 1.0, out=unit)
    unit *= 255
    bgr = cv2.applyColorMap(np.rint(unit, out=unit).astype(np.uint8), cmap)
    bgr[~ok] = 0
    return np.ascontiguousarray(bgr[:, :, ::-1])


def robust_range(values: np.ndarray, valid: np.ndarray | None = None,
                 percentiles: tuple[float, float] = (1.0, 99.0)) -> tuple[float, float]:
    """(low, high) percentiles of the finite (and valid) values; (0, 1) when there are none."""
    values = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(values) if valid is None else (np.isfinite(values) & valid)
    if not ok.any():
        return 0.0, 1.0
    return _spread(*np.percentile(values[ok], percentiles))


def _spread(low: float, high: float) -> tuple[float, float]:
    """A range of at least 1e-6 (a flat map still maps to one colour, without dividing by zero)."""
    return float(low), float(max(high, low + 1e-6))


def _positive_range(inv_hw: np.ndarray) -> tuple[float, float]:
    """`robust_range(inv, finite & > 0)` of float32 values: by the compiled kernel where it was built
    (np.percentile's numbers exactly, one selection instead of a sort-based pass)."""
    kernels = native.kernels()
    if kernels is None:
        return robust_range(inv_hw, np.isfinite(inv_hw) & (inv_hw > 0))
    count, low, high = kernels.positive_percentiles(inv_hw, inv_hw.size, 1.0, 99.0)
    return _spread(low, high) if count else (0.0, 1.0)


# The preview's palette: 255 levels of turbo (near = red, far = blue) and black (invalid) as index 255.
_PREVIEW_LEVELS = 255
_TURBO_RGB = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
_PREVIEW_PALETTE = np.vstack([_TURBO_RGB[np.rint(np.linspace(0, 255, _PREVIEW_LEVELS)).astype(int)],
                              [[0, 0, 0]]]).astype(np.uint8)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def palette_png(levels_hw: np.ndarray, palette_n3: np.ndarray) -> bytes:
    """An 8-bit palette PNG of uint8 indices into `palette_n3` (<= 256 RGB rows): one byte a pixel,
    so a third of an RGB PNG's data. Rows use the Sub filter, deflate level 1."""
    levels = np.asarray(levels_hw, dtype=np.uint8)
    h, w = levels.shape
    rows = np.empty((h, w + 1), np.uint8)
    rows[:, 0] = 1  # filter type Sub: each byte minus the one to its left (mod 256)
    rows[:, 1] = levels[:, 0]
    np.subtract(levels[:, 1:], levels[:, :-1], out=rows[:, 2:])
    header = struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0)  # 8 bits, colour type 3 (palette)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", header)
            + _png_chunk(b"PLTE", np.ascontiguousarray(palette_n3, dtype=np.uint8).tobytes())
            + _png_chunk(b"IDAT", zlib.compress(rows.tobytes(), 1)) + _png_chunk(b"IEND", b""))


def preview_levels(inv_depth_hw: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """Inverse depth -> uint8 H x W indices into the preview palette: round(254 (v - vmin) / (vmax - vmin))
    clipped to 0-254, 255 where invalid (not finite or <= 0). The range defaults to the 1st-99th
    percentile of the valid values."""
    inv = np.ascontiguousarray(inv_depth_hw, dtype=np.float32)
    auto = _positive_range(inv) if vmin is None or vmax is None else None  # not computed when both are given
    low = float(vmin) if vmin is not None else auto[0]
    high = float(vmax) if vmax is not None else auto[1]
    low32, scale32 = np.float32(low), np.float32((_PREVIEW_LEVELS - 1) / max(high - low, 1e-12))
    if (kernels := native.kernels()) is not None:  # one pass, the same float32 arithmetic
        levels = np.empty(inv.shape, np.uint8)
        kernels.preview_levels(inv, levels, inv.size, float(low32), float(scale32), _PREVIEW_LEVELS - 1)
        return levels
    valid = np.isfinite(inv) & (inv > 0)
    shifted = np.where(valid, inv, low32) - low32
    np.clip(shifted, 0.0, None, out=shifted)
    with np.errstate(over="ignore"):  # a huge inverse depth: inf, clipped to the top level
        levels = np.minimum(np.rint(shifted * scale32), _PREVIEW_LEVELS - 1).astype(np.uint8)  # ties to even
    levels[~valid] = _PREVIEW_LEVELS
    return levels


def write_preview_png(path: str | Path, inv_depth_hw: np.ndarray, vmin: float | None = None,
                      vmax: float | None = None) -> None:
    """Colour-mapped inverse depth (turbo: near = red, far = blue; invalid black) as PNG, atomically.
    The range defaults to the 1st-99th percentile of the valid (finite, > 0) inverse depths.

    A palette PNG of 255 turbo levels and black (`preview_levels`): it reads as RGB everywhere, is a
    third of an RGB PNG's size and takes ~2 ms instead of ~5 to write at 320x256 (measured here).
    """
    write_bytes(path, palette_png(preview_levels(inv_depth_hw, vmin, vmax), _PREVIEW_PALETTE))


def write_ply(path: str | Path, points_n3: np.ndarray, colors_n3_u8: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of float32 x y z (and uint8 red green blue), atomically."""
    points = np.asarray(points_n3, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors_n3_u8 is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(len(points), dtype=fields)
    vertices["x"], vertices["y"], vertices["z"] = points.T
    if colors_n3_u8 is not None:
        colors = np.asarray(colors_n3_u8, dtype=np.uint8).reshape(-1, 3)
        if len(colors) != len(points):
            raise ValueError(f"{len(points)} points but {len(colors)} colours")
        vertices["red"], vertices["green"], vertices["blue"] = colors.T
    props = "".join(f"property {'float' if t == '<f4' else 'uchar'} {n}\n" for n, t in fields)
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\n{props}end_header\n"
    write_bytes(path, header.encode("ascii") + vertices.tobytes())
