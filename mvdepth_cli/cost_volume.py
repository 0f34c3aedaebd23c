"""The plane-sweep cost volume of paper Eq. 2: absolute differences summed over colour channels,
averaged over measurement frames. Paths that agree: a compiled kernel, or OpenCV warps where it
was not built (fast, inference), and torch (differentiable, batched, also on CUDA).

Images are normalised, float32, H x W x 3 (OpenCV path) or B x 3 x H x W (torch path).
Homographies take *reference* pixels to *measurement* pixels (`geometry.plane_homographies`):
each plane samples the measurement image into the reference view. Out-of-view samples compare
against zero (zero padding), as in the authors' code; nothing is masked.
"""
from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from functools import partial

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from . import native

IMAGE_MEAN = 81.0
IMAGE_STD = 35.0
_WARP_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
_CV_THREADS_LOCK = threading.Lock()
_CV_SWEEPS = 0  # OpenCV sweeps running now (their warps with OpenCV's own threads off)
_CV_THREADS = 1  # OpenCV's thread count before the first of them, restored after the last


def _reset_after_fork() -> None:
    """A forked child may inherit the lock held, and no sweep runs in it: start afresh."""
    global _CV_THREADS_LOCK, _CV_SWEEPS
    _CV_THREADS_LOCK = threading.Lock()
    if _CV_SWEEPS:
        _CV_SWEEPS = 0
        cv2.setNumThreads(_CV_THREADS)


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_after_fork)


def normalize_image(rgb_hw3: np.ndarray, bgr: bool = False, mean: float = IMAGE_MEAN, std: float = IMAGE_STD) -> np.ndarray:
    """uint8 RGB H x W x 3 -> float32 (x - mean) / std, channel order BGR when `bgr` (the authors' weights)."""
    img = np.asarray(rgb_hw3, dtype=np.float32)
    if bgr:
        img = img[..., ::-1]
    return np.ascontiguousarray((img - mean) / std)


def authors_sampling(homs_d33: np.ndarray, width: int, height: int) -> np.ndarray:
    """Compose homographies with the authors' sampling convention.

    Their code normalises a sample position as (u' - W/2) / (W/2) and reads it with
    align_corners=True, i.e. it samples pixel u' (W - 1) / W instead of u'.
    """
    S = np.diag([(width - 1) / width, (height - 1) / height, 1.0])
    return S[None] @ np.asarray(homs_d33, dtype=np.float64)


def _sweep_planes(planes: range, ref_hw3: np.ndarray, meas_list_hw3: Sequence[np.ndarray],
                  homs_list_d33: Sequence[np.ndarray], cost_dhw: np.ndarray) -> None:
    """Fill cost_dhw[d] for d in `planes`: warp each frame, |warped - ref| in place, frames summed
    in 3 channels, then one channel sum scaled by 1/M straight into the output plane."""
    h, w = ref_hw3.shape[:2]
    bufs = [np.empty((h, w, 3), np.float32) for _ in meas_list_hw3]
    weights_13 = np.full((1, 3), 1.0 / len(meas_list_hw3), np.float32)
    for d in planes:
        for m, (meas_hw3, buf) in enumerate(zip(meas_list_hw3, bufs)):
            cv2.warpPerspective(meas_hw3, homs_list_d33[m][d], (w, h), dst=buf, flags=_WARP_FLAGS,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            cv2.absdiff(buf, ref_hw3, dst=buf)
            if m:
                cv2.add(bufs[0], buf, dst=bufs[0])
        cv2.transform(bufs[0], weights_13, dst=cost_dhw[d])


def cost_volume_fast(
    ref_hw3: np.ndarray,
    meas_list_hw3: Sequence[np.ndarray],
    homs_list_d33: Sequence[np.ndarray],
    out_dhw: np.ndarray | None = None,
    threads: int | None = None,
    planes_last: bool = False,
) -> np.ndarray:
    """Cost volume (D, H, W) float32 for inference: the compiled kernel (`native`) where it was
    built, else OpenCV warps (the same numbers to float32 rounding: both sample at float64 positions).

    ref_hw3, meas_list_hw3[m]: normalised float32 H x W x 3 (all the same size);
    homs_list_d33[m]: (D, 3, 3) reference-pixel -> measurement-pixel homographies of frame m;
    planes_last: the (D, H, W) result is a view of (H, W, D) memory (`cost.transpose(1, 2, 0)` is
    C-contiguous), the layout of a channels_last network input; out_dhw: optional float32 (D, H, W)
    array of that layout to fill. threads: the work is split over this many threads (None =
    OpenCV's thread count); OpenCV's own threading is off meanwhile (`opencv_single_threaded`: the
    same numbers whatever runs beside it), as parallelising each small warp costs more than it gains
    (and stalls on a busy machine).
    """
    if len(meas_list_hw3) == 0 or len(meas_list_hw3) != len(homs_list_d33):
        raise ValueError("need one (D, 3, 3) homography stack per measurement image, and at least one image")
    h, w = ref_hw3.shape[:2]
    n_planes = len(homs_list_d33[0])
    ref_hw3 = np.ascontiguousarray(ref_hw3, dtype=np.float32)
    meas_list_hw3 = [np.ascontiguousarray(m, dtype=np.float32) for m in meas_list_hw3]
    if out_dhw is None:
        cost = np.empty((h, w, n_planes) if planes_last else (n_planes, h, w), np.float32)
    else:
        cost = out_dhw.transpose(1, 2, 0) if planes_last else out_dhw
        if out_dhw.shape != (n_planes, h, w) or out_dhw.dtype != np.float32 or not cost.flags.c_contiguous:
            raise ValueError(f"out_dhw must be float32 {(n_planes, h, w)}, C-contiguous "
                             f"{'as (H, W, D)' if planes_last else ''}, got {out_dhw.dtype} {out_dhw.shape}")
    workers = max(1, min(opencv_threads() if threads is None else int(threads), n_planes))
    kernel = native.kernel("cost_rows")

    def run_opencv() -> None:
        if planes_last:
            cost[...] = planes_last_copy(_cost_opencv(ref_hw3, meas_list_hw3, homs_list_d33,
                                                      np.empty((n_planes, h, w), np.float32), workers), workers)
        else:
            _cost_opencv(ref_hw3, meas_list_hw3, homs_list_d33, cost, workers)

    if kernel is not None and (h + 3) * (w + 3) * 4 < 2**31:  # the kernel's tap offsets are 32-bit
        run_native = partial(_cost_native, kernel, ref_hw3, meas_list_hw3, homs_list_d33, cost, planes_last, workers)
        # planes-last, the kernel writes the network's layout directly where OpenCV needs a transposing
        # copy after it: no contest, and nothing measured
        path = "native" if planes_last else \
            cost_path((h, w, n_planes, len(meas_list_hw3), workers), run_native, run_opencv)
        (run_native if path == "native" else run_opencv)()
    else:
        run_opencv()
    return cost.transpose(2, 0, 1) if planes_last else cost


FALLBACK_MARGIN = 0.10
# best of 5 each, in turns: with 3, a host whose speed moves within seconds once took the kernel on a
# Zen 3 EPYC where OpenCV's warps were 17-27 % faster (measured 2026-12-21)
COST_PATH_REPEATS = 5
COST_PATHS: dict[tuple, str] = {}  # (H, W, D, frames, threads) of (D, H, W) volumes -> the faster path, once measured
_COST_PATHS_LOCK = threading.Lock()


def cost_path(key: tuple, run_native: Callable[[], None], run_opencv: Callable[[], None]) -> str:
    """'native' or 'opencv' for a (D, H, W) volume: the compiled kernel unless OpenCV's warps were
    faster by more than `FALLBACK_MARGIN` the first time a volume of this `key` was made in this process (both run on
    that call and fill the same output; their numbers agree to float32 rounding, not bit for bit,
    so near-ties keep the kernel and a machine keeps giving the same files). The kernel can lose on
    CPUs without AVX-512 (`benchmarks/speed.py` prints both paths' (D, H, W) volume at 320x256);
    planes-last, the network's layout, is not measured. MVDEPTH_COST_PATH=native|opencv skips the
    measurement."""
    forced = os.environ.get("MVDEPTH_COST_PATH", "auto").strip().lower()
    if forced in ("native", "opencv"):
        return forced
    with _COST_PATHS_LOCK:
        if key not in COST_PATHS:
            COST_PATHS[key] = faster_path({"native": run_native, "opencv": run_opencv}, repeats=COST_PATH_REPEATS,
                                          margin=FALLBACK_MARGIN)
        return COST_PATHS[key]


def faster_path(runs: dict[str, Callable[[], None]], repeats: int = 3, margin: float = 0.0) -> str:
    """The name of the fastest callable (each run `repeats` times in turn, best time of each); the
    first one keeps the place unless another is faster by more than `margin` (a fraction)."""
    best = {name: float("inf") for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            t0 = time.perf_counter()
            run()
            best[name] = min(best[name], time.perf_counter() - t0)
    first = next(iter(runs))
    fastest = min(best, key=best.get)
    return fastest if best[fastest] < best[first] * (1.0 - margin) else first


def padded_images(ref_hw3: np.ndarray, meas_list_hw3: Sequence[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """The compiled kernels' images: 4-channel pixels (one SSE load per tap pair), and measurement
    images with a border of zeros (taps outside read 0 without a branch: 1 pixel before, 2 after)."""
    h, w = ref_hw3.shape[:2]
    kernel = native.kernel("pad_rgb4")
    if kernel is not None:  # the same copies, without numpy's slow strided one
        def pad(img_hw3: np.ndarray, before: int, after: int) -> np.ndarray:
            out = np.empty((h + before + after, w + before + after, 4), np.float32)
            kernel(np.ascontiguousarray(img_hw3, dtype=np.float32), out, h, w, before, after)
            return out

        return pad(ref_hw3, 0, 0), [pad(m, 1, 2) for m in meas_list_hw3]
    ref4 = np.zeros((h, w, 4), np.float32)
    ref4[..., :3] = ref_hw3
    padded = []
    for meas_hw3 in meas_list_hw3:
        meas4 = np.zeros((h + 3, w + 3, 4), np.float32)
        meas4[1:h + 1, 1:w + 1, :3] = meas_hw3
        padded.append(meas4)
    return ref4, padded


def _cost_native(kernel: Callable[..., None], ref_hw3: np.ndarray, meas_list_hw3: Sequence[np.ndarray],
                 homs_list_d33: Sequence[np.ndarray], cost: np.ndarray, planes_last: bool, workers: int) -> None:
    """Fill cost ((D, H, W), or (H, W, D) where planes_last) by the compiled kernel, rows split over workers."""
    h, w = ref_hw3.shape[:2]
    ref4, padded = padded_images(ref_hw3, meas_list_hw3)
    homs = np.ascontiguousarray(np.stack([np.asarray(H, np.float64) for H in homs_list_d33]))  # (M, D, 3, 3)
    n_planes = homs.shape[1]
    native.run_parallel([partial(kernel, ref4, padded, homs, cost, n_planes, h, w, y0, y1, planes_last)
                         for y0, y1 in native.spans(h, workers)])


def _cost_opencv(ref_hw3: np.ndarray, meas_list_hw3: Sequence[np.ndarray], homs_list_d33: Sequence[np.ndarray],
                 cost_dhw: np.ndarray, workers: int) -> np.ndarray:
    """Fill cost_dhw by OpenCV warps, planes split over workers, OpenCV's own threads off."""
    n_planes = len(cost_dhw)
    with opencv_single_threaded():
        if workers == 1:
            _sweep_planes(range(n_planes), ref_hw3, meas_list_hw3, homs_list_d33, cost_dhw)
        else:
            native.run_parallel([partial(_sweep_planes, range(k, n_planes, workers), ref_hw3, meas_list_hw3,
                                         homs_list_d33, cost_dhw) for k in range(workers)])
    return cost_dhw


@contextmanager
def opencv_single_threaded() -> Iterator[None]:
    """OpenCV's own threading off (its thread count is process-wide) while any sweep of warps runs,
    restored when the last one ends. A warp's numbers depend on how OpenCV splits it into stripes
    (1 or 2 of its threads: a float32 step apart at a few pixels of a volume), and its busy pool runs a
    second thread's call in one stripe: frames predicted at once would differ from run to run."""
    global _CV_SWEEPS, _CV_THREADS
    with _CV_THREADS_LOCK:
        if _CV_SWEEPS == 0:
            _CV_THREADS = cv2.getNumThreads()
            cv2.setNumThreads(1)
        _CV_SWEEPS += 1
    try:
        yield
    finally:
        with _CV_THREADS_LOCK:
            _CV_SWEEPS -= 1
            if _CV_SWEEPS == 0:
                cv2.setNumThreads(_CV_THREADS)


def opencv_threads() -> int:
    """OpenCV's thread count as set by the caller, also while sweeps have it at 1: the default split of
    the work (threads=None), which should not depend on another thread's sweep."""
    with _CV_THREADS_LOCK:
        return _CV_THREADS if _CV_SWEEPS else cv2.getNumThreads()


def sample_grid(homs_bd33: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Normalised sampling grid (B, D, H, W, 2) for grid_sample(align_corners=True), in the homographies' dtype."""
    dtype = torch.float64 if homs_bd33.dtype == torch.float64 else torch.float32
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=homs_bd33.device),
                          torch.arange(width, dtype=dtype, device=homs_bd33.device), indexing="ij")
    pix_3n = torch.stack([u.flatten(), v.flatten(), torch.ones_like(u).flatten()])
    proj_bd3n = homs_bd33.to(dtype) @ pix_3n
    z_bdn = proj_bd3n[:, :, 2]
    z_bdn = torch.where(z_bdn.abs() < 1e-6, torch.full_like(z_bdn, 1e-6), z_bdn)
    uv_bd2n = proj_bd3n[:, :, :2] / z_bdn[:, :, None]
    gx = uv_bd2n[:, :, 0] * (2.0 / max(width - 1, 1)) - 1.0
    gy = uv_bd2n[:, :, 1] * (2.0 / max(height - 1, 1)) - 1.0
    b, d = homs_bd33.shape[:2]
    return torch.stack([gx, gy], dim=-1).reshape(b, d, height, width, 2)


def cost_volume_torch(
    ref_b3hw: torch.Tensor,
    meas_bm3hw: torch.Tensor,
    homs_bmd33: torch.Tensor,
) -> torch.Tensor:
    """Differentiable cost volume (B, D, H, W) by bilinear grid sampling (zero padding).

    ref_b3hw, meas_bm3hw: normalised images; homs_bmd33: per frame and plane reference -> measurement.
    In float64 it matches `cost_volume_fast` to ~1e-5; float32 sampling positions cost ~1e-4.
    """
    b, n_meas, c, h, w = meas_bm3hw.shape
    n_planes = homs_bmd33.shape[2]
    cost_bdhw = ref_b3hw.new_zeros((b, n_planes, h, w))
    for m in range(n_meas):
        grid_bdhw2 = sample_grid(homs_bmd33[:, m], h, w).to(ref_b3hw.dtype)
        for i in range(b):  # one batch item at a time keeps memory at D x 3 x H x W
            src_d3hw = meas_bm3hw[i, m].unsqueeze(0).expand(n_planes, c, h, w)
            warped_d3hw = F.grid_sample(src_d3hw, grid_bdhw2[i], mode="bilinear", padding_mode="zeros",
                                        align_corners=True)
            cost_bdhw[i] += (warped_d3hw - ref_b3hw[i].unsqueeze(0)).abs().sum(1)
    return cost_bdhw / n_meas


def planes_last_copy(cost_dhw: np.ndarray, threads: int | None = None) -> np.ndarray:
    """(D, H, W) float32 -> a (H, W, D) copy: the memory layout of a channels_last network input.

    Rows are split over `threads` (None = `cv2.getNumThreads()`); faster than torch's transposing copy.
    """
    d, h, w = cost_dhw.shape
    cost_dhw = np.ascontiguousarray(cost_dhw, dtype=np.float32)
    out_hwd = np.empty((h, w, d), np.float32)
    out_nd = out_hwd.reshape(h * w, d)
    workers = opencv_threads() if threads is None else int(threads)

    def rows(r0: int, r1: int) -> None:
        cv2.transpose(cost_dhw[:, r0:r1].reshape(d, -1), dst=out_nd[r0 * w:r1 * w])

    native.run_parallel([partial(rows, r0, r1) for r0, r1 in native.spans(h, workers)])
    return out_hwd
