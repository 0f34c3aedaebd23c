"""The semi-global matching sweeps over pixel rows: the compiled raster passes (`native`) where they
were built, else every path at once in torch ops (`_sweep`); the numbers agree to float32 rounding
(tests compare both with a per-pixel loop). Each compiled kernel is chosen in one function here:
`pixel_rows` (the volume as rows, and per-pixel spreads) and `aggregate_rows` (the sweep); the
selection of the minimum is `classical`'s. Knows nothing of planes or depth.

Pixel rows: (H*W, D + 1) float32, one row of plane costs per pixel (row-major) and a column of
+inf (a sentinel: label 0 of one row never sees the last label of the row before).
"""
from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from functools import partial

import numpy as np
import torch

from . import native


# Directions of travel (dy, dx) of the aggregation paths; pixel p takes over from p - (dy, dx).
SGM_PATHS: dict[int, tuple[tuple[int, int], ...]] = {
    4: ((0, 1), (0, -1), (1, 0), (-1, 0)),
    8: ((0, 1), (1, 1), (-1, 1), (0, -1), (1, -1), (-1, -1), (1, 0), (-1, 0)),
}


def pixel_rows(cost_dhw: np.ndarray, threads: int | None, spreads: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """A C-contiguous (D, H, W) volume -> (pixel rows (H*W, D+1) float32, and with `spreads` each
    pixel's median - min over its planes (H*W,) float32, else None): by the compiled `pixel_rows`
    (rows split over `threads`, None: the cores) where it was built, else numpy."""
    d, h, w = cost_dhw.shape
    kernel = native.kernel("pixel_rows")
    if kernel is None:
        rows_pe = _pixel_rows(cost_dhw)
        return rows_pe, (_spreads_p(rows_pe, d) if spreads else None)
    rows_pe = np.empty((h * w, d + 1), np.float32)
    spreads_p = np.empty(h * w if spreads else 1, np.float32)
    native.run_parallel([partial(kernel, cost_dhw, rows_pe, spreads_p, d, h, w, d + 1, y0, y1, spreads)
                         for y0, y1 in native.spans(h, native.workers(threads))])
    return rows_pe, (spreads_p if spreads else None)


def aggregate_rows(cost_pe: np.ndarray, h: int, w: int, p1: float, p2: float,
                   directions: Sequence[tuple[int, int]], threads: int | None) -> list[np.ndarray]:
    """The SGM aggregation of pixel rows over `directions` as a list of (H*W, D+1) float32 arrays whose
    sum is the total (column D scratch): by the compiled `sgm_pass` (the forward and the backward
    raster passes, on two threads when `threads` >= 2 or None) where it was built, else `_sweep`
    (one array; one torch thread unless `threads`)."""
    kernel = native.kernel("sgm_pass")
    if kernel is None:
        with torch_threads(1 if threads is None else threads):
            return [_sweep(torch.from_numpy(cost_pe), h, w, p1, p2, directions).numpy()]
    d = cost_pe.shape[1] - 1
    return raster_passes(directions, cost_pe, lambda total, backward, mask, accumulate: kernel(
        cost_pe, total, h, w, d, d + 1, p1, p2, backward, mask, accumulate), min(native.workers(threads), 2))


def _pixel_rows(cost_dhw: np.ndarray) -> np.ndarray:
    """(D, H, W) -> pixel rows (H*W, D + 1) float32 in numpy: one row of plane costs per pixel and
    a column of +inf (see `_sweep`)."""
    d, h, w = cost_dhw.shape
    cost_pe = np.empty((h * w, d + 1), np.float32)
    cost_pe[:, :d] = cost_dhw.reshape(d, h * w).T  # numpy's strided copy: faster here than torch's or OpenCV's
    cost_pe[:, d] = np.inf
    return cost_pe


def _spreads_p(cost_pd: np.ndarray, n: int | None = None) -> np.ndarray:
    """Per pixel median - min over the first n (all) columns of a (P, D) array; extra columns must be
    +inf (they sort last). np.sort on rows is far faster than np.median here, more so contiguous."""
    sorted_pd = np.sort(cost_pd, axis=1)
    n = sorted_pd.shape[1] if n is None else n
    return 0.5 * (sorted_pd[:, (n - 1) // 2] + sorted_pd[:, n // 2]) - sorted_pd[:, 0]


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


def path_directions(paths: int, directions: Sequence[tuple[int, int]] | None) -> Sequence[tuple[int, int]]:
    """The (dy, dx) directions of `paths` (4 or 8: `SGM_PATHS`), or `directions` where given, checked."""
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
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with torch's intra-op thread count at `threads` (None: as it is)."""
    before = torch.get_num_threads()
    if threads is not None:
        check_threads(threads)
        torch.set_num_threads(int(threads))
    try:
        with torch.inference_mode():
            yield
    finally:
        torch.set_num_threads(before)


def check_threads(threads: int | None) -> None:
    """ValueError unless `threads` is None or a positive integer."""
    if threads is not None and (int(threads) != threads or threads < 1):
        raise ValueError(f"threads must be a positive integer or None, got {threads}")


def check_penalties(p1: float, p2: float) -> None:
    """ValueError unless both SGM penalties are finite and >= 0."""
    if not (np.isfinite(p1) and np.isfinite(p2) and p1 >= 0 and p2 >= 0):
        raise ValueError(f"SGM penalties must be finite and >= 0, got P1={p1}, P2={p2}")


