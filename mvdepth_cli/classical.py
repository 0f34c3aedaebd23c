"""Classical depth from the plane-sweep cost volume: winner-take-all after a box filter, and
semi-global matching (Hirschmueller 2005) with the planes as labels.

Every function takes the cost volume `cost_dhw` float32 (D, H, W), lower = better match, plane 0 =
far, and the planes' inverse depths `inv_depths_d` (1/m, `geometry.inverse_depth_planes`), and
returns inverse depth (H, W) float32 in 1/m. Planes uniform in inverse depth make neighbouring
labels neighbouring inverse depths, which is what the SGM penalties P1 / P2 assume.

SGM runs on the compiled kernels (`native`) where they were built: two raster passes of 4 paths
each (forward and backward, on two threads), reading the volume and writing the total once per
pass. Without them `_sweep` advances all paths at once in torch ops; the numbers agree to float32
rounding (tests compare both with a per-pixel loop).
"""
from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from functools import partial

import cv2
import numpy as np
import torch

from . import native

# Directions of travel (dy, dx) of the aggregation paths; pixel p takes over from p - (dy, dx).
SGM_PATHS: dict[int, tuple[tuple[int, int], ...]] = {
    4: ((0, 1), (0, -1), (1, 0), (-1, 0)),
    8: ((0, 1), (1, 1), (-1, 1), (0, -1), (1, -1), (-1, -1), (1, 0), (-1, 0)),
}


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


def _pixel_rows(cost_dhw: np.ndarray) -> torch.Tensor:
    """(D, H, W) -> (H*W, D + 1) float32 tensor: one row of plane costs per pixel (row-major) and
    a column of +inf (see `_sweep`)."""
    d, h, w = cost_dhw.shape
    cost_pe = np.empty((h * w, d + 1), np.float32)
    cost_pe[:, :d] = cost_dhw.reshape(d, h * w).T  # numpy's strided copy is the fastest here (~5 ms)
    cost_pe[:, d] = np.inf
    return torch.from_numpy(cost_pe)


def _spreads_p(cost_pd: np.ndarray, n: int | None = None) -> np.ndarray:
    """Per pixel median - min over the first n (all) columns of a (P, D) array; extra columns must be
    +inf (they sort last). np.sort on rows is far faster than np.median here, more so contiguous."""
    sorted_pd = np.sort(cost_pd, axis=1)
    n = sorted_pd.shape[1] if n is None else n
    return 0.5 * (sorted_pd[:, (n - 1) // 2] + sorted_pd[:, n // 2]) - sorted_pd[:, 0]


def _pixel_spreads(cost_dhw: np.ndarray, threads: int | None = None) -> np.ndarray:
    """Per pixel (median over planes - min over planes) of a C-contiguous (D, H, W) volume -> (H*W,)."""
    if native.kernels() is not None:
        return _native_rows(cost_dhw, _workers(threads), spreads=True)[1]
    return _spreads_p(_pixel_rows(cost_dhw).numpy(), cost_dhw.shape[0])


def cost_spread(cost_dhw: np.ndarray) -> float:
    """s = median over pixels of (median over planes - min over planes), in cost units (>= 0)."""
    return float(np.median(_pixel_spreads(_check_volume(cost_dhw))))


def _schedule(h: int, w: int, directions: Sequence[tuple[int, int]]) -> tuple[torch.Tensor, list[list[int]]]:
    """State rows of the sweep that runs every path at once.

    Each path owns a block of rows, one per scanline: rows y for paths that move along x (diagonals
    included), columns x for vertical ones. At step t a block treats one image line, the column
    x = t (W-1-t going left) or the row y = t (H-1-t going up), and its row r takes over from
    row prev_r[r] of step t-1; prev_r = R (the number of rows) is a zero row: a path enters there.
    Paths that treat the same line are adjacent, one entry of `lines` [first row, paths, rows per
    path, dy, dx, steps] (dy = 0 for lines along x); longest-running lines first, so the rows
    still running at any step are a prefix.
    """
    by_line: dict[tuple[int, int], list[int]] = {}
    for dy, dx in directions:  # checked by `_directions`
        by_line.setdefault((0, dx) if dx else (dy, 0), []).append(dy)
    prevs, lines, base = [], [], 0
    for (line_dy, line_dx), dys in sorted(by_line.items(), key=lambda item: -(w if item[0][1] else h)):
        n, steps = (h, w) if line_dx else (w, h)
        lines.append([base, len(dys), n, line_dy, line_dx, steps])
        for dy in dys:
            src = torch.arange(n) - (dy if line_dx else 0)  # the predecessor of row y lies on row y - dy
            prevs.append(torch.where((src >= 0) & (src < n), base + src, -1))
            base += n
    prev_r = torch.cat(prevs)
    prev_r[prev_r < 0] = base
    return prev_r, lines


def _sweep(cost_pe: torch.Tensor, h: int, w: int, p1: float, p2: float,
           directions: Sequence[tuple[int, int]]) -> torch.Tensor:
    """Sum over `directions` of L_r, shape (H*W, D+1) float32 (column D scratch); cost_pe from `_pixel_rows`.

    The recursion is run as min(L - m, L[d-1] - m + P1, L[d+1] - m + P1, P2) with m = min_k L, the
    same numbers as the issue's form. Rows carry a +inf sentinel after the D labels so that the
    d +- 1 neighbours are a shift of the flattened state: label 0 of one row never sees the last
    label of the row before. All pixels of all lines of all paths advance together.
    """
    e = cost_pe.shape[1]
    cost_hwe = cost_pe.view(h, w, e)
    total_pe = torch.zeros(h * w, e)
    total_hwe = total_pe.view(h, w, e)
    prev_r, lines = _schedule(h, w, directions)
    rows = len(prev_r)
    state_re = torch.zeros(rows + 1, e)  # row `rows` stays zero
    state_re[:, -1] = float("inf")
    prev_re, work_re, min_r1 = torch.empty(rows, e), torch.empty(rows, e), torch.empty(rows, 1)
    line_sum_ne = torch.empty(max(h, w), e)
    # per line: its paths' rows as one (paths, n, e) block, so that adding the line's costs to all of
    # them, and summing them for the total, are one op each (each op costs microseconds of dispatch)
    blocks = [(prev_re[base:base + count * n].view(count, n, e), state_re[base:base + count * n].view(count, n, e),
               line_sum_ne[:n]) for base, count, n, _, _, _ in lines]
    views = {}  # per number of running rows: the prefixes of the buffers
    for t in range(max(line[5] for line in lines)):
        running = [k for k, line in enumerate(lines) if t < line[5]]
        last = lines[running[-1]]
        active = last[0] + last[1] * last[2]
        if active not in views:
            prev, work = prev_re[:active], work_re[:active]
            views[active] = (prev_r[:active], prev, work, min_r1[:active], prev.view(-1), work.view(-1))
        prev_a, prev, work, min_a1, prev_flat, work_flat = views[active]
        torch.index_select(state_re, 0, prev_a, out=prev)
        torch.amin(prev, dim=1, keepdim=True, out=min_a1)
        prev.sub_(min_a1)
        torch.add(prev, p1, out=work)
        torch.minimum(prev_flat[1:], work_flat[:-1], out=prev_flat[1:])
        torch.minimum(prev_flat[:-1], work_flat[1:], out=prev_flat[:-1])
        prev.clamp_(max=p2)
        for k in running:
            _, count, _, dy, dx, _ = lines[k]
            prev_cne, state_cne, line_sum = blocks[k]
            if dx:
                x = t if dx > 0 else w - 1 - t
                cost_ne, total_ne = cost_hwe[:, x], total_hwe[:, x]
            else:
                y = t if dy > 0 else h - 1 - t
                cost_ne, total_ne = cost_hwe[y], total_hwe[y]
            torch.add(prev_cne, cost_ne, out=state_cne)
            if count == 1:
                total_ne.add_(state_cne[0])
            else:  # paths that share the line are summed in cache first: one pass over the big total
                torch.sum(state_cne, dim=0, out=line_sum)
                total_ne.add_(line_sum)
    return total_pe


def _native_passes(directions: Sequence[tuple[int, int]]) -> list[tuple[bool, int]]:
    """Directions -> raster passes of the compiled sweep, (backward, 4-bit path mask) each; a direction
    given twice goes to a further pass, so that it is counted twice as in `_sweep`."""
    passes: list[list[int]] = [[0, 0]]  # masks of forward, backward passes, in pairs
    for dy, dx in directions:
        backward = dy < 0 or (dy == 0 and dx < 0)
        bit = 1 << (0 if dy == 0 else 3 if dx == 0 else 1 if dx == dy else 2)
        for pair in passes:
            if not pair[backward] & bit:
                pair[backward] |= bit
                break
        else:
            passes.append([0, 0])
            passes[-1][backward] = bit
    return [(bool(b), mask) for pair in passes for b, mask in enumerate(pair) if mask]


def raster_passes(directions: Sequence[tuple[int, int]], like: np.ndarray, run_pass: Callable[..., None],
                  workers: int) -> list[np.ndarray]:
    """Run a compiled SGM kernel's raster passes for `directions`: `run_pass(total, backward, mask,
    accumulate)` fills or adds to `total`. Returns arrays shaped as `like` whose sum is the
    aggregation, one for the forward and one for the backward passes (so the sums are the same on 1
    or 2 threads); with workers >= 2 the two run at once."""
    passes = _native_passes(directions)
    groups = [group for group in ([p for p in passes if not p[0]], [p for p in passes if p[0]]) if group]
    totals = [np.empty_like(like) for _ in groups]

    def run(group: list[tuple[bool, int]], total: np.ndarray) -> None:
        for k, (backward, mask) in enumerate(group):
            run_pass(total, backward, mask, k > 0)

    calls = [partial(run, group, total) for group, total in zip(groups, totals)]
    if workers >= 2:
        native.run_parallel(calls)
    else:
        for call in calls:
            call()
    return totals


def _sweep_native(cost_pe: np.ndarray, h: int, w: int, p1: float, p2: float,
                  directions: Sequence[tuple[int, int]], workers: int) -> list[np.ndarray]:
    """`_sweep` by the compiled kernels: `raster_passes` of `sgm_pass` over pixel rows (H*W, E)."""
    kernels = native.kernels()
    d = cost_pe.shape[1] - 1
    return raster_passes(directions, cost_pe, lambda total, backward, mask, accumulate: kernels.sgm_pass(
        cost_pe, total, h, w, d, d + 1, p1, p2, backward, mask, accumulate), workers)


def _native_rows(cost_dhw: np.ndarray, workers: int, spreads: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """`_pixel_rows` (as numpy) and, if asked, `_spreads_p` by the compiled kernels, rows split over workers."""
    kernels = native.kernels()
    d, h, w = cost_dhw.shape
    rows_pe = np.empty((h * w, d + 1), np.float32)
    spreads_p = np.empty(h * w, np.float32) if spreads else np.empty(1, np.float32)
    native.run_parallel([partial(kernels.pixel_rows, cost_dhw, rows_pe, spreads_p, d, h, w, d + 1, y0, y1, spreads)
                         for y0, y1 in native.spans(h, workers)])
    return rows_pe, spreads_p if spreads else None


def _workers(threads: int | None) -> int:
    """Threads for the compiled kernels: `threads`, or (None) this machine's cores (at most 8)."""
    if threads is None:
        return max(1, min(os.cpu_count() or 1, 8))
    return int(threads)


def _directions(paths: int, directions: Sequence[tuple[int, int]] | None) -> Sequence[tuple[int, int]]:
    if directions is not None:
        if len(directions) == 0:
            raise ValueError("need at least one path direction")
        for dy, dx in directions:
            if (dy, dx) == (0, 0) or max(abs(dy), abs(dx)) != 1:
                raise ValueError(f"path direction must be one of the 8 neighbours, got {(dy, dx)}")
        return directions
    if paths not in SGM_PATHS:
        raise ValueError(f"paths must be one of {sorted(SGM_PATHS)}, got {paths}")
    return SGM_PATHS[paths]


@contextmanager
def _torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with torch's intra-op thread count at `threads` (None: as it is)."""
    before = torch.get_num_threads()
    if threads is not None:
        _check_threads(threads)
        torch.set_num_threads(int(threads))
    try:
        with torch.inference_mode():
            yield
    finally:
        torch.set_num_threads(before)


def _check_threads(threads: int | None) -> None:
    if threads is not None and (int(threads) != threads or threads < 1):
        raise ValueError(f"threads must be a positive integer or None, got {threads}")


def _check_penalties(p1: float, p2: float) -> None:
    if not (np.isfinite(p1) and np.isfinite(p2) and p1 >= 0 and p2 >= 0):
        raise ValueError(f"SGM penalties must be finite and >= 0, got P1={p1}, P2={p2}")


def sgm_aggregate(cost_dhw: np.ndarray, p1: float, p2: float, paths: int = 8,
                  directions: Sequence[tuple[int, int]] | None = None, threads: int | None = None) -> np.ndarray:
    """Semi-global aggregation (D, H, W) float32: sum over paths r of
    L_r(p, d) = C(p, d) + min(L_r(p-r, d), L_r(p-r, d+-1) + P1, min_k L_r(p-r, k) + P2) - min_k L_r(p-r, k),
    with L_r = C where the path enters the image. `paths` 8 (axis-aligned and diagonal) or 4
    (axis-aligned); `directions` (dy, dx) pairs instead pick the paths, e.g. one for tests.

    `threads`: with the compiled kernels (`native`), the forward and backward raster passes run on
    two threads when threads >= 2 (None: this machine's cores). Without them the sweep is ~7000
    small torch ops, and None means one thread: 2 make them ~1.3x faster on an idle 2-core
    machine, but while other processes hold the cores every op can wait for a descheduled thread
    (measured 0.3-20 s per 320x256x64 volume, against 0.13-0.3 s on one).
    """
    cost_dhw = _check_volume(cost_dhw)
    _check_penalties(p1, p2)
    _check_threads(threads)
    d, h, w = cost_dhw.shape
    directions = _directions(paths, directions)
    cost_pe = _native_rows(cost_dhw, _workers(threads), spreads=False)[0] if native.kernels() is not None \
        else _pixel_rows(cost_dhw).numpy()
    total_pe = _aggregate_rows(cost_pe, h, w, float(p1), float(p2), directions, threads)
    return cv2.transpose(total_pe)[:d].reshape(d, h, w)  # rows 0..D-1 of the transpose: contiguous


def _aggregate_rows(cost_pe: np.ndarray, h: int, w: int, p1: float, p2: float,
                    directions: Sequence[tuple[int, int]], threads: int | None) -> np.ndarray:
    """The SGM aggregation of pixel rows (`_pixel_rows` as numpy) -> (H*W, D+1) float32: the compiled
    raster passes summed where they were built, else `_sweep` (one thread unless `threads`)."""
    if native.kernels() is not None:
        totals = _sweep_native(cost_pe, h, w, p1, p2, directions, min(_workers(threads), 2))
        total_pe = totals[0]
        for other in totals[1:]:
            np.add(total_pe, other, out=total_pe)
        return total_pe
    with _torch_threads(1 if threads is None else threads):
        return _sweep(torch.from_numpy(cost_pe), h, w, p1, p2, directions).numpy()


def sgm_inverse_depth(cost_dhw: np.ndarray, inv_depths_d: np.ndarray, p1_factor: float = 2.0,
                      p2_factor: float = 64.0, paths: int = 8, threads: int | None = None) -> np.ndarray:
    """SGM inverse depth (H, W) float32, 1/m: P1 = p1_factor s, P2 = p2_factor s with s = `cost_spread`,
    `sgm_aggregate` (paths, threads as there), then `winner_take_all` with its parabola.

    Where s is 0 (more than half the pixels see no difference between planes) the mean spread
    stands in for it, so that large textureless images still get smoothed. A volume without any
    information (every pixel's costs equal over the planes) gives the far plane everywhere.
    """
    cost_dhw = _check_volume(cost_dhw, inv_depths_d)
    _check_penalties(p1_factor, p2_factor)
    _check_threads(threads)
    d, h, w = cost_dhw.shape
    directions = _directions(paths, None)
    kernels = native.kernels()
    if kernels is not None:
        cost_pe, spreads_p = _native_rows(cost_dhw, _workers(threads), spreads=True)
    else:
        cost_pe = _pixel_rows(cost_dhw)
        spreads_p = _spreads_p(cost_pe.numpy(), d)
    spread = float(np.median(spreads_p))
    if spread <= 0.0:
        spread = float(spreads_p.mean())
    p1, p2 = p1_factor * spread, p2_factor * spread
    if kernels is not None:
        totals = _sweep_native(cost_pe, h, w, p1, p2, directions, min(_workers(threads), 2))
        if d > 1024:  # beyond the kernel's stack buffer: numpy's argmin and parabola
            total = totals[0] if len(totals) == 1 else np.add(totals[0], totals[1], out=totals[0])
            total[:, d] = np.inf
            return _refine_minimum(total, np.argmin(total, axis=1)[:, None], d, inv_depths_d, axis=1).reshape(h, w)
        second = totals[-1]  # ignored where there is one
        position = np.empty(h * w, np.float64)
        native.run_parallel([partial(kernels.select_minimum, totals[0], second, position, d, d + 1, first, stop,
                                     len(totals) > 1) for first, stop in native.spans(h * w, _workers(threads))])
        return _label_to_inv_depth(position, inv_depths_d).reshape(h, w)
    with _torch_threads(1 if threads is None else threads):
        total = _sweep(cost_pe, h, w, p1, p2, directions).numpy()
    total[:, d] = np.inf  # contiguous rows: argmin over them is ~2x faster than over the first d columns
    i = np.argmin(total, axis=1)[:, None]
    return _refine_minimum(total, i, d, inv_depths_d, axis=1).reshape(h, w)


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
