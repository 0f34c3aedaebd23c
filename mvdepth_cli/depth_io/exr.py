"""OpenEXR files through the OpenEXR package (3.x API; OpenCV 5 from PyPI has no EXR codec): one
float32 channel written uncompressed, any channel read.

The library writes them: a hand encoder of the same bytes (shipped until #16) was 0-0.7 ms a frame
faster at 320x256-640x480 (1.0-1.6x over runs), about 1 % of a sequence frame's time in the writer
thread, which runs behind inference (`benchmarks/exr_write.py`; results/exr_write.json): it did not
pay for its code.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR

from ..atomic import atomic_path
from ..errors import file_error, one_line
from .files import read_file_bytes

_HEADER = {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}  # copied per file: File() adds to it


def write_exr(path: str | Path, array_hw: np.ndarray, channel: str = "Y") -> None:
    """Write one float32 H x W channel as an uncompressed scanline EXR (the OpenEXR library), atomically.

    Uncompressed on purpose: ZIP makes predicted inverse depth barely smaller (float mantissas are
    noise to it) and is several times slower to write (`benchmarks/exr_write.py`).
    """
    pixels = np.ascontiguousarray(np.asarray(array_hw), dtype=np.float32)
    if pixels.ndim != 2:
        raise ValueError(f"write_exr expects H x W, got shape {pixels.shape}")
    if pixels.size == 0:
        raise ValueError(f"write_exr cannot write an empty {pixels.shape[1]}x{pixels.shape[0]} image")
    with atomic_path(path) as tmp, OpenEXR.File(dict(_HEADER), {channel: pixels}) as exr:
        exr.write(str(tmp))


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
