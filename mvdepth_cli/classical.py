"""Classical depth from the plane-sweep cost volume: winner-take-all after a box filter, and
semi-global matching (Hirschmueller 2005) with the planes as labels.

Every function takes the cost volume `cost_dhw` float32 (D, H, W), lower = better match, plane 0 =
far, and the planes' inverse depths `inv_depths_d` (1/m, `geometry.inverse_depth_planes`), and
returns inverse depth (H, W) float32 in 1/m. Planes uniform in inverse depth make neighbouring
labels neighbouring inverse depths, which is what the SGM penalties P1 / P2 assume.

SGM (`sgm_aggregate`, `sgm_inverse_depth`) runs its sweeps in `sgm_sweep`: two compiled raster
passes of 4 paths each (forward and backward, on two threads) where the kernels were built, else
every path at once in torch ops; the numbers agree to float32 rounding (tests compare both with a
per-pixel loop). The minimum's selection chooses its kernel in `_select_rows`.
"""
from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import cv2
import numpy as np

from . import native
from .sgm_sweep import aggregate_rows, check_penalties, check_threads, path_directions, pixel_rows


def _check_volume(cost_dhw: np.ndarray, inv_depths_d: np.ndarray | None = None,
                  contiguous: bool = True) -> np.ndarray:
    """float32 (D, H, W) of the cost (C-contiguous, unless `contiguous` is False: then any layout, e.g.
    a view of planes-last memory, as it is); raises ValueError on a bad shape or non-finite costs."""
    cost_dhw = np.ascontiguousarray(cost_dhw, dtype=np.float32) if contiguous else np.asarray(cost_dhw, np.float32)
    if cost_dhw.ndim != 3 or min(cost_dhw.shape) < 1:
        raise ValueError(f"cost volume must be (D, H, W), got shape {cost_dhw.shape}")
    if inv_depths_d is not None and np.shape(inv_depths_d) != (cost_dhw.shape[0],):
        raise ValueError(f"need one inverse depth per plane ({cost_dhw.shape[0]}), got shape {np.shape(inv_depths_d)}")
    if not np.isfinite(cost_dhw).all():
        raise ValueError("cost volume has non-finite values")
    return cost_dhw


def winner_take_all(cost: np.ndarray, inv_depths_d: np.ndarray, axis: int = 0) -> np.ndarray:
    """Cheapest plane along `axis` refined by a parabola through it and its two neighbours.

    The parabola's vertex (offset within +-0.5 plane) is mapped to inverse depth by linear
    interpolation between planes; the first and last plane, and flat minima, are not refined, so
    the answer stays inside the planes' range. Returns float32 of cost's shape without `axis`.
    """
    i = np.expand_dims(np.argmin(cost, axis=axis), axis)
    return _refine_minimum(cost, i, cost.shape[axis], inv_depths_d, axis)


def _refine_minimum(cost: np.ndarray, i: np.ndarray, n: int, inv_depths_d: np.ndarray, axis: int) -> np.ndarray:
    """`winner_take_all`'s parabola around the cheapest plane i (kept dims) of the first n along `axis`."""
    return _label_to_inv_depth(_refined_position(cost, i, n, axis), inv_depths_d)


def _refined_position(cost: np.ndarray, i: np.ndarray, n: int, axis: int) -> np.ndarray:
    """The fractional plane index (float64, `axis` dropped) of the parabola's vertex through plane i
    (kept dims) of the first n along `axis` and its two neighbours, within +-0.5 of i; i itself at the
    first and last plane and where the costs do not curve upwards."""
    c_lo = np.take_along_axis(cost, np.maximum(i - 1, 0), axis).astype(np.float64)
    c_mid = np.take_along_axis(cost, i, axis).astype(np.float64)
    c_hi = np.take_along_axis(cost, np.minimum(i + 1, n - 1), axis).astype(np.float64)
    curvature = c_lo - 2.0 * c_mid + c_hi
    refine = (i > 0) & (i < n - 1) & (curvature > 0)
    offset = np.where(refine, (c_lo - c_hi) / (2.0 * np.where(refine, curvature, 1.0)), 0.0)
    return np.squeeze(i + np.clip(offset, -0.5, 0.5), axis)


def _label_to_inv_depth(position: np.ndarray, inv_depths_d: np.ndarray) -> np.ndarray:
    """Fractional plane index (float64, within [0, D-1]) -> inverse depth float32, linear between planes."""
    inv_depths = np.asarray(inv_depths_d, dtype=np.float64)
    n = len(inv_depths)
    if n == 1:
        return np.full(position.shape, inv_depths[0], np.float32)
    lower = np.minimum(position.astype(np.intp), n - 2)  # np.interp's linear pieces, without its search
    frac = position - lower
    return (inv_depths[lower] * (1.0 - frac) + inv_depths[lower + 1] * frac).astype(np.float32)


def planesweep_inverse_depth(cost_dhw: np.ndarray, inv_depths_d: np.ndarray, box: int = 5) -> np.ndarray:
    """Mean-filter each plane over a box x box window (reflected borders), then `winner_take_all`."""
    cost_dhw = _check_volume(cost_dhw, inv_depths_d)
    if int(box) != box or box < 1:
        raise ValueError(f"box must be a positive integer, got {box}")
    if box > 1:
        filtered_dhw = np.empty_like(cost_dhw)
        for d in range(cost_dhw.shape[0]):
            cv2.blur(cost_dhw[d], (int(box), int(box)), dst=filtered_dhw[d], borderType=cv2.BORDER_REFLECT_101)
        cost_dhw = filtered_dhw
    return winner_take_all(cost_dhw, inv_depths_d, axis=0)


def cost_spread(cost_dhw: np.ndarray) -> float:
    """s = median over pixels of (median over planes - min over planes), in cost units (>= 0)."""
    return float(np.median(pixel_rows(_check_volume(cost_dhw), None, spreads=True)[1]))


def sgm_aggregate(cost_dhw: np.ndarray, p1: float, p2: float, paths: int = 8,
                  directions: Sequence[tuple[int, int]] | None = None, threads: int | None = None) -> np.ndarray:
    """Semi-global aggregation (D, H, W) float32: sum over paths r of
    L_r(p, d) = C(p, d) + min(L_r(p-r, d), L_r(p-r, d+-1) + P1, min_k L_r(p-r, k) + P2) - min_k L_r(p-r, k),
    with L_r = C where the path enters the image. `paths` 8 (axis-aligned and diagonal) or 4
    (axis-aligned); `directions` (dy, dx) pairs instead pick the paths, e.g. one for tests.

    `threads`: with the compiled kernels (`native`), the forward and backward raster passes run on
    two threads when threads >= 2 (None: this machine's cores). Without them the sweep is thousands
    of small torch ops, and None means one thread: while other processes hold the cores every op
    can wait for a descheduled thread, which makes more threads far slower on a busy machine.
    """
    cost_dhw = _check_volume(cost_dhw)
    check_penalties(p1, p2)
    check_threads(threads)
    d, h, w = cost_dhw.shape
    cost_pe = pixel_rows(cost_dhw, threads, spreads=False)[0]
    totals = aggregate_rows(cost_pe, h, w, float(p1), float(p2), path_directions(paths, directions), threads)
    for other in totals[1:]:
        np.add(totals[0], other, out=totals[0])
    return cv2.transpose(totals[0])[:d].reshape(d, h, w)  # rows 0..D-1 of the transpose: contiguous


def sgm_inverse_depth(cost_dhw: np.ndarray, inv_depths_d: np.ndarray, p1_factor: float = 2.0,
                      p2_factor: float = 64.0, paths: int = 8, threads: int | None = None) -> np.ndarray:
    """SGM inverse depth (H, W) float32, 1/m: P1 = p1_factor s, P2 = p2_factor s with s = `cost_spread`,
    `sgm_aggregate` (paths, threads as there), then `winner_take_all` with its parabola.

    Where s is 0 (more than half the pixels see no difference between planes) the mean spread
    stands in for it, so that large textureless images still get smoothed. A volume without any
    information (every pixel's costs equal over the planes) gives the far plane everywhere.
    """
    cost_dhw = _check_volume(cost_dhw, inv_depths_d)
    check_penalties(p1_factor, p2_factor)
    check_threads(threads)
    d, h, w = cost_dhw.shape
    directions = path_directions(paths, None)
    cost_pe, spreads_p = pixel_rows(cost_dhw, threads, spreads=True)
    spread = float(np.median(spreads_p))
    if spread <= 0.0:
        spread = float(spreads_p.mean())
    totals = aggregate_rows(cost_pe, h, w, p1_factor * spread, p2_factor * spread, directions, threads)
    return _select_rows(totals, d, inv_depths_d, threads).reshape(h, w)


def _select_rows(totals: list[np.ndarray], d: int, inv_depths_d: np.ndarray, threads: int | None) -> np.ndarray:
    """`winner_take_all` over the first d columns of the sum of `totals` ((P, D+1) float32 arrays, which
    it may overwrite) -> (P,) float32 inverse depth: by the compiled `select_minimum` (one pass over
    both, pixels split over `threads`) where it was built and d fits its stack buffer, else numpy."""
    kernel = native.kernel("select_minimum")
    if kernel is not None and d <= 1024:
        n = totals[0].shape[0]
        position = np.empty(n, np.float64)
        native.run_parallel([partial(kernel, totals[0], totals[-1], position, d, d + 1, first, stop, len(totals) > 1)
                             for first, stop in native.spans(n, native.workers(threads))])
        return _label_to_inv_depth(position, inv_depths_d)
    total = totals[0] if len(totals) == 1 else np.add(totals[0], totals[1], out=totals[0])
    total[:, d] = np.inf  # contiguous rows: argmin over them is faster than over the first d columns
    return _refine_minimum(total, np.argmin(total, axis=1)[:, None], d, inv_depths_d, axis=1)


def hybrid_statistics(cost_dhw: np.ndarray) -> tuple[float, float]:
    """(spread, residual) of a cost volume over every other row and column (a quarter of the pixels:
    the medians barely move, and the per-pixel medians are the costliest step).

    spread: the median over pixels of (median - min over planes), in cost units (its mean where the
    median is 0): the hybrid's penalty scale, `cost_spread` on fewer pixels. residual: the median
    over pixels of min / median over planes, in [0, 1] (1 where a pixel's median is 0): how much of
    a pixel's typical mismatch its best plane keeps; near 0 where the images match exactly (no
    sensor noise, blur or exposure change), larger the noisier the photometry."""
    d = cost_dhw.shape[0]
    # pixel rows of plane costs (a plain gather from the network's planes-last memory), sorted
    sorted_pd = np.sort(np.ascontiguousarray(cost_dhw[:, ::2, ::2].transpose(1, 2, 0), dtype=np.float32)
                        .reshape(-1, d), axis=1)
    lowest = sorted_pd[:, 0]
    median = 0.5 * (sorted_pd[:, (d - 1) // 2] + sorted_pd[:, d // 2])
    spreads = median - lowest
    spread = float(np.median(spreads))
    ratio = np.divide(lowest, median, out=np.ones_like(median), where=median > 0)
    return (spread if spread > 0.0 else float(spreads.mean())), float(np.median(ratio))


def hybrid_spread(cost_dhw: np.ndarray) -> float:
    """The spread of `hybrid_statistics`: `cost_spread` over a quarter of the pixels, its mean where
    the median is 0."""
    return hybrid_statistics(cost_dhw)[0]
