"""Colour pictures of values: OpenCV colour maps over a robust range, and the depth preview, an
8-bit palette PNG of 255 turbo levels (near = red, far = blue) and black (invalid)."""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

from ..atomic import write_bytes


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
    """`robust_range(inv, finite & > 0)` of float32 values. No compiled version: one (a selection
    instead of np.percentile's sort) measured 0.9-1.1x of this at 320x256 and 640x480 (#16)."""
    return robust_range(inv_hw, np.isfinite(inv_hw) & (inv_hw > 0))


# The preview's palette: 255 levels of turbo (near = red, far = blue) and black (invalid) as index 255.
_PREVIEW_LEVELS = 255
_TURBO_RGB = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
_PREVIEW_PALETTE = np.vstack([_TURBO_RGB[np.rint(np.linspace(0, 255, _PREVIEW_LEVELS)).astype(int)],
                              [[0, 0, 0]]]).astype(np.uint8)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def palette_png(levels_hw: np.ndarray, palette_n3: np.ndarray) -> bytes:
    """An 8-bit palette PNG of uint8 indices into `palette_n3` (<= 256 RGB rows): one byte a pixel,
    so a third of an RGB PNG's data. Rows use the Sub filter, deflate level 1. Written by hand rather
    than by Pillow (not a dependency): Pillow's palette PNG at its fastest level is slower and about
    45 % larger (no row filter), `benchmarks/io_formats.py`."""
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
    # no compiled version: a one-pass one measured 1.2-1.6x faster, under 0.3 ms a frame (#16)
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
    third of an RGB PNG's size and several times faster to write than OpenCV's RGB PNG
    (`benchmarks/io_formats.py`).
    """
    write_bytes(path, palette_png(preview_levels(inv_depth_hw, vmin, vmax), _PREVIEW_PALETTE))
