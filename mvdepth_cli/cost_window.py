"""The cost volume restricted to per-pixel windows of planes (the hybrid's refinement, `refine`):
pixel (y, x) gets planes lo[y, x] .. lo[y, x] + k - 1 of `cost_volume.cost_volume_fast`'s volume,
(H, W, k) float32. The compiled kernel makes only those where the planes' homographies are affine
in one parameter (fronto-parallel planes: `affine_homographies`); otherwise the whole volume is
made and the windows taken from it (`window_costs`). Same numbers to float32 rounding.
"""
from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import numpy as np

from . import native
from .cost_volume import cost_volume_fast, opencv_threads, padded_images


def affine_homographies(homs_list_d33: Sequence[np.ndarray],
                        rtol: float = 1e-9) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """H_d = base_m + step_d delta_m for every frame m and plane d, as fronto-parallel planes' homographies
    are (step = the planes' inverse depths, up to an affine map) -> (base (M, 9), delta (M, 9), step (D,))
    float64, or None where the homographies are not of that form (to rtol of their largest entry)."""
    homs = np.stack([np.asarray(H, np.float64).reshape(-1, 9) for H in homs_list_d33])  # (M, D, 9)
    base, delta = homs[:, 0], homs[:, -1] - homs[:, 0]
    norms = (delta ** 2).sum(1)
    widest = int(np.argmax(norms))
    if norms[widest] == 0.0:
        step = np.zeros(homs.shape[1])
    else:
        step = (homs[widest] - base[widest]) @ delta[widest] / norms[widest]
    fit = base[:, None] + step[None, :, None] * delta[:, None]
    if np.abs(fit - homs).max() > rtol * max(np.abs(homs).max(), 1e-300):
        return None
    return np.ascontiguousarray(base), np.ascontiguousarray(delta), np.ascontiguousarray(step)


def window_costs(cost_dhw: np.ndarray, lo_hw: np.ndarray, k: int) -> np.ndarray:
    """The (H, W, k) window costs of a full (D, H, W) volume: column j = plane lo + j."""
    d, h, w = cost_dhw.shape
    lo = np.asarray(lo_hw, np.intp)
    if lo.shape != (h, w) or k < 1 or k > d or lo.min() < 0 or lo.max() + k > d:
        raise ValueError(f"windows of {k} planes from {lo.shape} first planes do not fit a volume of shape {cost_dhw.shape}")
    planes = lo[None] + np.arange(k)[:, None, None]
    return np.ascontiguousarray(np.take_along_axis(cost_dhw, planes, 0).transpose(1, 2, 0), dtype=np.float32)


def cost_volume_window(ref_hw3: np.ndarray, meas_list_hw3: Sequence[np.ndarray],
                       homs_list_d33: Sequence[np.ndarray], lo_hw: np.ndarray, k: int,
                       threads: int | None = None) -> np.ndarray:
    """The cost volume restricted to per-pixel windows of planes -> (H, W, k) float32: pixel (y, x)
    gets planes lo_hw[y, x] .. lo_hw[y, x] + k - 1 of `cost_volume_fast`'s volume (the same numbers
    to float32 rounding), at ~k / D of its cost where the compiled kernel was built and the planes'
    homographies are `affine_homographies` (else the whole volume is made and the windows taken from
    it). Inputs as `cost_volume_fast`; lo_hw int (H, W)."""
    if len(meas_list_hw3) == 0 or len(meas_list_hw3) != len(homs_list_d33):
        raise ValueError("need one (D, 3, 3) homography stack per measurement image, and at least one image")
    h, w = ref_hw3.shape[:2]
    n_planes = len(homs_list_d33[0])
    lo = np.ascontiguousarray(lo_hw, dtype=np.int32)
    if lo.shape != (h, w) or not 1 <= k <= n_planes or lo.min() < 0 or lo.max() + k > n_planes:
        raise ValueError(f"windows of {k} planes from first planes of shape {lo.shape} (range {lo.min()}.."
                         f"{lo.max()}) do not fit {n_planes} planes of a {h}x{w} image")
    kernel = native.kernel("window_cost_rows")
    affine = affine_homographies(homs_list_d33) if kernel is not None else None
    if affine is None or (h + 3) * (w + 3) * 4 >= 2**31:
        return window_costs(cost_volume_fast(ref_hw3, meas_list_hw3, homs_list_d33, threads=threads), lo, k)
    ref4, padded = padded_images(ref_hw3, meas_list_hw3)
    out = np.empty((h, w, k), np.float32)
    workers = max(1, opencv_threads() if threads is None else int(threads))
    native.run_parallel([partial(kernel, ref4, padded, *affine, lo, out, n_planes, h, w, k, y0, y1)
                         for y0, y1 in native.spans(h, workers)])
    return out

