"""OpenEXR files: one float32 channel written by `exr_bytes` (byte for byte what the OpenEXR library
writes for it, tested), read through the OpenEXR package (3.x API; OpenCV 5 from PyPI has no EXR codec).
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import OpenEXR

from ..atomic import write_bytes
from ..errors import file_error, one_line
from .files import read_file_bytes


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
    read_file_bytes(path)  # clear errors for missing / empty files
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            channels = {name: ch.pixels for name, ch in exr.channels().items()}
    except Exception as e:  # OpenEXR raises RuntimeError/ValueError with its own wording
        raise file_error(path, f"not a readable EXR file ({one_line(e)})") from None
    if not channels:
        raise file_error(path, "EXR file has no channels")
    if channel is not None and channel not in channels:
        raise file_error(path, f"EXR file has no channel {channel!r} (has {', '.join(channels)})")
    name = channel or next((c for c in ("Y", "R") if c in channels), next(iter(channels)))
    pixels = np.asarray(channels[name])
    if pixels.ndim != 2:
        raise file_error(path, f"EXR channel {name!r} is not a single H x W plane")
    return pixels.astype(np.float32)
