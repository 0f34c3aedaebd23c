#!/usr/bin/env python
"""The hand-written file code against the library that could do it, on the same inputs in one run:
`image_header.read_header` (PNG / JPEG headers, the preflight of every frame) against Pillow's
`Image.open` (+ the same end-marker check), and `depth_io.palette_png` (the preview) against
Pillow's palette PNG at its fastest level and OpenCV's RGB PNG. Median microseconds and bytes.
Pillow is not a dependency of mvdepth; without it only the OpenCV row is printed.

    python benchmarks/io_formats.py [--reps 300]
"""
from __future__ import annotations

import argparse
import io
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import textured_image  # noqa: E402

from mvdepth_cli.depth_io.preview import _PREVIEW_PALETTE, palette_png  # noqa: E402
from mvdepth_cli.image_header import read_header  # noqa: E402

try:
    from PIL import Image
except ImportError:  # not a dependency
    Image = None


def median_us(fn: Callable[[], object], reps: int) -> float:
    fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def pillow_header(path: Path, exif: bool) -> tuple:
    """What `read_header` gives, by Pillow: size, mode, EXIF orientation, and the end marker in the tail."""
    with Image.open(path) as im:
        size, mode = im.size, im.mode
        orientation = im.getexif().get(0x0112, 1) if exif else 1  # a PNG's getexif decodes the image
    with open(path, "rb") as f:
        f.seek(max(0, f.seek(0, 2) - 4096))
        tail = f.read()
    return size, mode, orientation, b"IEND" in tail or b"\xff\xd9" in tail


def headers(folder: Path, reps: int) -> None:
    img = textured_image(480, 640)
    for ext, exif in ((".png", False), (".jpg", True)):
        path = folder / f"frame{ext}"
        cv2.imwrite(str(path), img[:, :, ::-1])
        hand = median_us(lambda: read_header(path), reps)
        line = f"header of a 640x480 {ext[1:].upper()}: image_header {hand:.0f} us"
        if Image is not None:
            pil = median_us(lambda: pillow_header(path, exif), reps)
            line += f", Pillow {pil:.0f} us ({pil / hand:.1f}x)"
        print(line)


def previews(reps: int) -> None:
    for w, h in ((320, 256), (640, 480)):
        inv = cv2.resize(textured_image(h // 8, w // 8, blur=2)[..., 0].astype(np.float32), (w, h))
        levels = np.clip((inv - inv.min()) / (inv.max() - inv.min()) * 254, 0, 254).astype(np.uint8)
        runs = {"hand": lambda: palette_png(levels, _PREVIEW_PALETTE),
                "OpenCV RGB": lambda: cv2.imencode(".png", _PREVIEW_PALETTE[levels][..., ::-1],
                                                   [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes()}
        if Image is not None:
            def pillow() -> bytes:
                im = Image.fromarray(levels, "P")
                im.putpalette(_PREVIEW_PALETTE.tobytes())
                out = io.BytesIO()
                im.save(out, "PNG", compress_level=1)
                return out.getvalue()
            runs["Pillow"] = pillow
        figures = {name: (median_us(fn, max(3, reps // 10)), len(fn())) for name, fn in runs.items()}
        print(f"preview PNG {w}x{h}: " + ", ".join(f"{name} {us:.0f} us {size / 1e3:.1f} kB"
                                                  for name, (us, size) in figures.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=300)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        headers(Path(tmp), args.reps)
    previews(args.reps)


if __name__ == "__main__":
    main()
