#!/usr/bin/env python
"""Each compiled kernel (`mvdepth_cli/_native.c`) against the numpy / torch code that runs without
it, on the same inputs in the same run: median ms of both and the ratio (numpy / compiled; above 1:
the C pays). Per frame of `sequence` / `predict` at the output resolution: inverse depth to depth,
uint16 depth codes, the metric sums; the SGM and hybrid-refinement paths at 320x256 (sweep,
rows, selection); and the hybrid's image preparation at 320x256 (local contrast, padded images).
`speed.py` prints the same table. (The preview's percentile range and palette levels had kernels
too; measured 0.9-1.1x and 1.2-1.6x here, they were removed in #16.)

    python benchmarks/native_kernels.py [--size 640x480] [--reps 50] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mvdepth_cli import native
from mvdepth_cli.classical import sgm_inverse_depth
from mvdepth_cli.contrast import local_contrast
from mvdepth_cli.cost_volume import padded_images
from mvdepth_cli.depth_io import depth_to_uint16, inverse_to_depth
from mvdepth_cli.geometry import inverse_depth_planes
from mvdepth_cli.metrics import depth_metrics
from mvdepth_cli.refine import select_in_window, window_planes, window_sgm_aggregate


def _median_ms(fn: Callable[[], object], reps: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def frame_maps(width: int, height: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A predicted inverse depth map (1/m, smooth, 0.02-2, a few invalid pixels), its depth and a
    ground truth (float32, 10 % invalid), as a frame's outputs and scoring see them."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    inv = (0.3 + 0.25 * np.sin(x / 37.0) * np.cos(y / 23.0) + 0.05 * rng.random((height, width))).astype(np.float32)
    inv[rng.random((height, width)) < 0.01] = np.nan
    depth = inverse_to_depth(inv)
    gt = (depth * (1 + 0.1 * rng.standard_normal((height, width)))).astype(np.float32)
    gt[rng.random((height, width)) < 0.1] = 0.0
    return {"inv": inv, "depth": depth, "gt": gt}


def frame_kernels(width: int, height: int) -> dict[str, Callable[[], object]]:
    m = frame_maps(width, height)
    return {
        "inverse_to_depth": lambda: inverse_to_depth(m["inv"]),
        "depth_codes": lambda: depth_to_uint16(m["depth"], 5000.0),
        "metric_sums": lambda: depth_metrics(m["depth"], m["gt"]),
    }


def sgm_kernels(width: int = 320, height: int = 256, n_planes: int = 64) -> dict[str, Callable[[], object]]:
    """The SGM (pixel_rows, sgm_pass, select_minimum) and the hybrid's windows, window SGM and
    selection (window_planes, window_sgm_pass, window_select_inv) on one thread, as a frame worker
    runs them."""
    rng = np.random.default_rng(1)
    cost = (3 * rng.random((n_planes, height, width))).astype(np.float32)
    inv_depths = inverse_depth_planes(n_planes)
    prior = np.full((height, width), inv_depths[n_planes // 2], np.float32)
    lo = window_planes(prior, inv_depths, 7)
    window = (3 * rng.random((height, width, 15))).astype(np.float32)
    total = window_sgm_aggregate(window, lo, 0.2, 0.8, threads=1)
    lo3 = window_planes(prior, inv_depths, 3)
    window3 = np.ascontiguousarray(window[..., :7])
    varied = rng.uniform(inv_depths.min(), inv_depths.max(), (height, width)).astype(np.float32)
    return {
        "window_planes (+-3 planes, a random prior)": lambda: window_planes(varied, inv_depths, 3),
        "sgm (pixel_rows + sgm_pass + select_minimum)": lambda: sgm_inverse_depth(cost, inv_depths, threads=1),
        "window_sgm_pass (+-7 planes)": lambda: window_sgm_aggregate(window, lo, 0.2, 0.8, threads=1),
        "window_sgm_pass (+-3 planes)": lambda: window_sgm_aggregate(window3, lo3, 0.2, 0.8, threads=1),
        "window_select_inv (+-7 planes)": lambda: select_in_window(total, lo, inv_depths, prior, window, 0.5, threads=1),
    }


def image_kernels(width: int = 320, height: int = 256) -> dict[str, Callable[[], object]]:
    """The hybrid's preparation of three images on one thread: local contrast (sigma 3 px) and the
    cost kernels' zero-bordered 4-channel copies (`padded_images`)."""
    rng = np.random.default_rng(2)
    imgs = [rng.uniform(-2.0, 2.0, (height, width, 3)).astype(np.float32) for _ in range(3)]
    return {
        "local_contrast (3 images)": lambda: [local_contrast(img, 3.0, threads=1) for img in imgs],
        "padded_images (3 images)": lambda: padded_images(imgs[0], imgs[1:]),
    }


def compare(kernels: dict[str, Callable[[], object]], reps: int) -> list[dict]:
    """Per kernel: median ms with the compiled kernels and without, and numpy / compiled."""
    rows = []
    for name, fn in kernels.items():
        with native.using(True):
            compiled = _median_ms(fn, reps)
        with native.using(False):
            fallback = _median_ms(fn, reps)
        rows.append({"kernel": name, "compiled_ms": compiled, "numpy_ms": fallback, "ratio": fallback / compiled})
    return rows


def run(width: int = 640, height: int = 480, reps: int = 50) -> dict[str, list[dict]]:
    """Both tables (per frame at width x height; SGM at 320x256 with fewer repetitions)."""
    if not native.available():
        raise SystemExit("the compiled kernels were not built: nothing to compare")
    return {f"per frame, {width}x{height}": compare(frame_kernels(width, height), reps),
            "SGM, 320x256x64, 1 thread": compare(sgm_kernels(), max(3, reps // 10)),
            "images, 320x256x3, 1 thread": compare(image_kernels(), max(3, reps // 5))}


def print_tables(tables: dict[str, list[dict]]) -> None:
    for title, rows in tables.items():
        print(f"compiled kernel vs numpy ({title}): " + "; ".join(
            f"{r['kernel']} {r['compiled_ms']:.2f} vs {r['numpy_ms']:.2f} ms ({r['ratio']:.1f}x)" for r in rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="640x480", help="per-frame maps WIDTHxHEIGHT")
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    tables = run(width, height, args.reps)
    print_tables(tables)
    if args.json:
        args.json.write_text(json.dumps(tables, indent=1))


if __name__ == "__main__":
    main()
