"""Writing one float32 inverse-depth channel as EXR: mvdepth's writer (`depth_io.write_exr`: the
OpenEXR library into `atomic.atomic_path`, uncompressed) against the hand encoder it replaced
(`hand_exr_bytes` below, then `atomic.write_bytes`: byte for byte the same file, checked here) and
against the library with ZIP compression (size ratio printed too).

    python benchmarks/exr_write.py [--repeats 200] [--dir FOLDER] [--json FILE]

Prints per frame size the median and 10th-90th percentile ms of each (calls interleaved) and their
ratio; `--dir /dev/shm` leaves the disk out.
"""
from __future__ import annotations

import argparse
import json
import struct
import tempfile
import time
from pathlib import Path

import numpy as np
import OpenEXR

from mvdepth_cli.atomic import atomic_path, write_bytes
from mvdepth_cli.depth_io import write_exr

SIZES = ((320, 256), (540, 360), (640, 480), (1296, 968))  # (width, height): network, HoloLens, VGA, 7-Scenes-like


def _exr_attribute(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def hand_exr_bytes(array_hw: np.ndarray, channel: str = "Y") -> bytes:
    """One float32 H x W channel as an uncompressed scanline OpenEXR file (version 2, single part),
    in one numpy pass: the header (attributes in name order), the table of line offsets, then per
    line its y, its byte count and its W little-endian floats. Byte for byte what the library
    writes (checked in `main`); mvdepth shipped it until this benchmark showed it did not pay."""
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


def zip_write_exr(path: Path, inv_hw: np.ndarray) -> None:
    """The library's ZIP-compressed file, atomically."""
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp, OpenEXR.File(header, {"Y": inv_hw}) as exr:
        exr.write(str(tmp))


def _times_ms(fns: dict, repeats: int) -> dict[str, np.ndarray]:  # noqa: ANN001 - callables of no arguments
    """ms of each callable, interleaved (one call of each per round), so that a busy machine's drift
    reaches all of them alike."""
    out = {name: np.empty(repeats) for name in fns}
    for k in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            out[name][k] = (time.perf_counter() - t0) * 1e3
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--dir", type=Path, default=None, help="where to write (default: a temporary folder)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    results = []
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        folder = Path(tmp)
        for w, h in SIZES:
            # an inverse depth map's kind of content: a smooth slope (1-3 m) with 1 % noise in it
            y, x = np.mgrid[0:h, 0:w] / max(w, h)
            inv = (1.0 / (1.0 + 2.0 * x + y) * (1.0 + 0.01 * rng.standard_normal((h, w)))).astype(np.float32)
            write_exr(folder / "lib.exr", inv)
            assert (folder / "lib.exr").read_bytes() == hand_exr_bytes(inv), "the two files differ"
            zip_write_exr(folder / "zip.exr", inv)
            row = {"size": f"{w}x{h}",
                   "zip_size_ratio": (folder / "zip.exr").stat().st_size / (folder / "lib.exr").stat().st_size}
            fns = {"hand": lambda: write_bytes(folder / "hand.exr", hand_exr_bytes(inv)),
                   "library": lambda: write_exr(folder / "lib.exr", inv),
                   "hand_encode_only": lambda: hand_exr_bytes(inv),
                   "library_zip": lambda: zip_write_exr(folder / "zip.exr", inv)}
            _times_ms(fns, 3)  # warm
            for name, t in _times_ms(fns, args.repeats).items():
                row[name] = {"median_ms": float(np.median(t)), "p10_ms": float(np.percentile(t, 10)),
                             "p90_ms": float(np.percentile(t, 90))}
            row["library_over_hand"] = row["library"]["median_ms"] / row["hand"]["median_ms"]
            results.append(row)
            print(f"{w}x{h}: hand {row['hand']['median_ms']:.3f} ms (encode {row['hand_encode_only']['median_ms']:.3f}), "
                  f"OpenEXR {row['library']['median_ms']:.3f} ms "
                  f"(p10-p90 {row['library']['p10_ms']:.3f}-{row['library']['p90_ms']:.3f}); "
                  f"library / hand {row['library_over_hand']:.2f}x; ZIP {row['library_zip']['median_ms']:.3f} ms, "
                  f"{row['zip_size_ratio']:.3f} of the size")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
