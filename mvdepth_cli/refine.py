"""Refinement at the output resolution: the cost volume and SGM limited per pixel to a window of
planes around a prior (the network's estimate), as tSGM does coarse-to-fine.

A pixel's window is the K = 2 window + 1 consecutive planes lo..lo+K-1 around the plane nearest
its prior (shifted, not cut, at the ends of the plane range: `window_planes`). Window costs are
(H, W, K) float32, column k = plane lo + k, lower = better, the volume of `cost_volume` restricted
to the window (`cost_window.cost_volume_window`; `cost_window.window_costs` from a full volume).
`window_sgm_aggregate` is semi-global aggregation over them: a path's predecessor holds other
planes, so its states are aligned plane by plane and a plane outside its window counts as +inf
(reachable only through the P2 jump). With every pixel's window
spanning all planes it is `classical.sgm_aggregate`. Where neighbouring planes are far apart in the
images, labels can go between them (`subdivided_planes`, `labels_per_plane`): the same machinery
over a finer, still uniform, set of inverse depths. Nothing here knows of the network.

The compiled kernels (`native`) do both where they were built; the numpy code here gives the same
numbers to float32 rounding (tests compare them) and is the reference.
"""
from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import cv2
import numpy as np

from . import native
from .classical import _label_to_inv_depth, _refined_position
from .geometry import plane_step_px
from .sgm_sweep import check_penalties, check_threads, path_directions, raster_passes
from .cost_window import cost_volume_window


MAX_WINDOW_LABELS = 15  # +-15 labels (31): the most the window SGM kernel's vector path takes
SUB_PERCENTILE = 90.0  # the image motion per plane that sets the labels: its 90th percentile over the prior's pixels


def subdivided_planes(inv_depths_d: np.ndarray, homs_list_d33: Sequence[np.ndarray],
                      n: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """n labels per interval between neighbouring planes -> ((D - 1) n + 1,) inverse depths (1/m),
    uniform in inverse depth between neighbours (every n-th one a plane of `inv_depths_d`), and
    their homographies, one stack per measurement frame. Exact: a fronto-parallel plane's
    homography K_m (R + t n^T / d) K_r^-1 is affine in its inverse depth 1/d."""
    n = int(n)
    if n < 1:
        raise ValueError(f"need at least one label per plane interval, got {n}")
    inv = np.asarray(inv_depths_d, np.float64)
    if n == 1:
        return np.asarray(inv_depths_d), list(homs_list_d33)
    t_f = np.arange((len(inv) - 1) * n + 1) / n
    i0 = np.minimum(np.floor(t_f).astype(np.intp), len(inv) - 2)
    frac = t_f - i0

    def between(per_plane: np.ndarray) -> np.ndarray:  # (D, ...) -> ((D - 1) n + 1, ...), linear in t
        a = np.asarray(per_plane, np.float64)
        w = frac.reshape(-1, *([1] * (a.ndim - 1)))
        return a[i0] * (1.0 - w) + a[i0 + 1] * w

    return between(inv).astype(np.asarray(inv_depths_d).dtype), [between(H) for H in homs_list_d33]


def labels_per_plane(prior_inv_hw: np.ndarray, inv_depths_d: np.ndarray, homs_list_d33: Sequence[np.ndarray],
                     sub_px: float, window: int) -> int:
    """How many labels each plane interval needs for neighbouring labels to be at most `sub_px`
    apart in the measurement images (`geometry.plane_step_px` at the prior's planes, its
    `SUB_PERCENTILE`th percentile over every 4th pixel of every 4th row), within
    +-`MAX_WINDOW_LABELS` labels for +-`window` planes -> n >= 1."""
    if not (np.isfinite(sub_px) and sub_px > 0):
        raise ValueError(f"sub-plane step must be finite and > 0 pixels, got {sub_px}")
    h, w = np.shape(prior_inv_hw)
    step_px = plane_step_px(list(homs_list_d33), w, h)
    every_4th = np.asarray(prior_inv_hw, np.float64)[::4, ::4]  # a statistic: a 16th of the pixels tells it
    plane = np.interp(every_4th, inv_depths_d, np.arange(len(inv_depths_d)))
    at_prior = step_px[np.clip(plane.astype(np.intp), 0, len(step_px) - 1)]
    n = int(np.ceil(np.percentile(at_prior, SUB_PERCENTILE) / sub_px))
    return max(1, min(n, MAX_WINDOW_LABELS // max(int(window), 1)))


def window_planes(prior_inv_hw: np.ndarray, inv_depths_d: np.ndarray, window: int) -> np.ndarray:
    """First plane (int32, (H, W)) of each pixel's window of min(2 window + 1, D) planes around the
    plane nearest its prior inverse depth (1/m); non-finite priors take the far plane's window."""
    inv = np.asarray(inv_depths_d, np.float64)
    d = len(inv)
    if int(window) != window or window < 0:
        raise ValueError(f"window must be an integer >= 0, got {window}")
    span = min(2 * int(window), d - 1)
    order = np.argsort(inv)  # plane 0 = far: ascending inverse depths, but any order is accepted
    kernel = native.kernel("window_planes")
    if kernel is not None and d > 1:
        prior32 = np.ascontiguousarray(prior_inv_hw, dtype=np.float32)
        lo = np.empty(prior32.shape, np.int32)
        kernel(prior32, np.ascontiguousarray(inv[order]), order.astype(np.int32), lo, d, span, 0, lo.size)
        return lo
    prior = np.asarray(prior_inv_hw, np.float64)
    if d > 1:
        prior = np.where(np.isfinite(prior), prior, inv[order[0]])
        position = np.interp(prior, inv[order], np.arange(d, dtype=np.float64))
        nearest = order[np.clip(np.rint(position), 0, d - 1).astype(np.intp)]
    else:
        nearest = np.zeros(prior.shape, np.intp)
    return np.clip(nearest - span // 2, 0, d - 1 - span).astype(np.int32)


def _step(c_nk: np.ndarray, lo_n: np.ndarray, prev_nk: np.ndarray, prev_lo_n: np.ndarray, p1: float,
          p2: float) -> np.ndarray:
    """One path step for N pixels: L = c + min(L'(j), L'(j -+ 1) + P1, m + P2) - m over each pixel's
    planes j, L' its predecessor's states (+inf outside the predecessor's window), m = min L'."""
    n, k = c_nk.shape
    m = prev_nk.min(1, keepdims=True)
    padded = np.full((n, k + 2), np.inf, np.float32)
    padded[:, 1:k + 1] = prev_nk
    same = (lo_n - prev_lo_n)[:, None] + np.arange(1, k + 1)  # plane lo + j in the padded predecessor
    at = lambda off: np.take_along_axis(padded, np.clip(same + off, 0, k + 1), 1)  # noqa: E731
    v = np.minimum(at(0), np.minimum(at(-1) + np.float32(p1), at(1) + np.float32(p1)))
    return c_nk + (np.minimum(v, m + np.float32(p2)) - m)


def _path_numpy(cost_hwk: np.ndarray, lo_hw: np.ndarray, p1: float, p2: float, dy: int, dx: int) -> np.ndarray:
    """L_r (H, W, K) of one path direction (dy, dx): pixel p takes over from p - (dy, dx)."""
    h, w, _ = cost_hwk.shape
    out = np.empty_like(cost_hwk)
    if dy == 0:
        xs = range(w) if dx > 0 else range(w - 1, -1, -1)
        for t, x in enumerate(xs):
            out[:, x] = cost_hwk[:, x] if t == 0 else \
                _step(cost_hwk[:, x], lo_hw[:, x], out[:, x - dx], lo_hw[:, x - dx], p1, p2)
        return out
    ys = range(h) if dy > 0 else range(h - 1, -1, -1)
    cols = np.arange(w)
    src = cols - dx
    has = (src >= 0) & (src < w)
    for t, y in enumerate(ys):
        out[y] = cost_hwk[y]
        if t > 0:
            yp = y - dy
            out[y, has] = _step(cost_hwk[y, has], lo_hw[y, has], out[yp, src[has]], lo_hw[yp, src[has]], p1, p2)
    return out


def window_sgm_aggregate(cost_hwk: np.ndarray, lo_hw: np.ndarray, p1: float, p2: float, paths: int = 8,
                         directions: Sequence[tuple[int, int]] | None = None,
                         threads: int | None = None) -> np.ndarray:
    """Semi-global aggregation (H, W, K) float32 of window costs: the sum over paths r of
    L_r(p, j) = C(p, j) + min(L_r(p-r, j), L_r(p-r, j+-1) + P1, min L_r(p-r) + P2) - min L_r(p-r)
    over the planes j of p's window, L_r(p-r, j) = +inf where j is outside p-r's window, L_r = C
    where the path enters the image. paths / directions as `classical.sgm_aggregate`; threads:
    the compiled forward and backward passes run on two threads when >= 2 (None: the cores)."""
    cost_hwk = np.ascontiguousarray(cost_hwk, dtype=np.float32)
    if cost_hwk.ndim != 3 or min(cost_hwk.shape) < 1:
        raise ValueError(f"window costs must be (H, W, K), got shape {cost_hwk.shape}")
    if not np.isfinite(cost_hwk).all():
        raise ValueError("window costs have non-finite values")
    h, w, k = cost_hwk.shape
    lo_hw = np.ascontiguousarray(lo_hw, dtype=np.int32)
    if lo_hw.shape != (h, w):
        raise ValueError(f"first planes of shape {lo_hw.shape} for window costs of shape {cost_hwk.shape}")
    check_penalties(p1, p2)
    check_threads(threads)
    directions = path_directions(paths, directions)
    kernel = native.kernel("window_sgm_pass")
    if kernel is not None:
        totals = raster_passes(directions, cost_hwk, lambda total, backward, mask, accumulate: kernel(
            cost_hwk, lo_hw, total, h, w, k, float(p1), float(p2), backward, mask, accumulate),
            min(native.workers(threads), 2))
        for other in totals[1:]:
            np.add(totals[0], other, out=totals[0])
        return totals[0]
    total = np.zeros_like(cost_hwk)
    for dy, dx in directions:
        total += _path_numpy(cost_hwk, lo_hw, float(p1), float(p2), dy, dx)
    return total


def select_in_window(total_hwk: np.ndarray, lo_hw: np.ndarray, inv_depths_d: np.ndarray,
                     prior_inv_hw: np.ndarray, cost_hwk: np.ndarray | None = None, band: float | None = None,
                     threads: int | None = None) -> np.ndarray:
    """Per pixel the cheapest of its window's planes, refined by the parabola through it and its two
    neighbours (as `classical.winner_take_all`) -> inverse depth (H, W) float32, 1/m. The prior is kept
    where the window says nothing about it: its minimum on the window's edge (the true one may lie
    beyond; the plane range's own ends do not count), every total in the window equal, or every one
    of the pixel's own window costs `cost_hwk` (None: the total) equal (neighbours' windows that
    differ shape the total even where the images say nothing); and, with a `band`, wherever the
    minimum's inverse depth differs from the prior's by more than band x the prior's (a window of
    planes uniform in inverse depth spans ever more relative depth towards the far end)."""
    if band is not None and not (np.isfinite(band) and band >= 0):
        raise ValueError(f"band must be finite and >= 0, got {band}")
    h, w, k = total_hwk.shape
    cost_hwk = total_hwk if cost_hwk is None else cost_hwk
    if np.shape(cost_hwk) != total_hwk.shape:
        raise ValueError(f"costs of shape {np.shape(cost_hwk)} for a total of shape {total_hwk.shape}")
    d = len(inv_depths_d)
    if np.shape(lo_hw) != (h, w) or np.shape(prior_inv_hw) != (h, w):
        raise ValueError(f"first planes {np.shape(lo_hw)} and prior {np.shape(prior_inv_hw)} for a total of shape "
                         f"{total_hwk.shape}")
    prior = np.ascontiguousarray(prior_inv_hw, dtype=np.float32).reshape(-1)
    kernel = native.kernel("window_select_inv")
    if kernel is not None:
        total = np.ascontiguousarray(total_hwk, dtype=np.float32)
        cost = np.ascontiguousarray(cost_hwk, dtype=np.float32)
        lo32 = np.ascontiguousarray(lo_hw, dtype=np.int32)
        inv = np.ascontiguousarray(inv_depths_d, dtype=np.float64)
        out = np.empty(h * w, np.float32)
        native.run_parallel([partial(kernel, total, cost, lo32, inv, prior, out, k, d, p0, p1)
                             for p0, p1 in native.spans(h * w, native.workers(threads))])
        return _banded(out, prior, band).reshape(h, w)
    sub = total_hwk.reshape(h * w, k)
    lo = np.asarray(lo_hw, np.int64).reshape(-1)
    best = np.argmin(sub, 1)
    out = _label_to_inv_depth(lo + _refined_position(sub, best[:, None], k, axis=1), inv_depths_d)
    on_edge = ((best == 0) & (lo > 0)) | ((best == k - 1) & (lo + k - 1 < d - 1))
    own = np.asarray(cost_hwk).reshape(h * w, k)
    flat = (sub.max(1) == sub.min(1)) | (own.max(1) == own.min(1))
    return _banded(np.where(on_edge | flat, prior, out), prior, band).reshape(h, w)


def _banded(inv_p: np.ndarray, prior_p: np.ndarray, band: float | None) -> np.ndarray:
    """inv_p where it is within band x prior of the prior (everywhere for None), else the prior; float32."""
    if band is None:
        return inv_p.astype(np.float32)
    with np.errstate(invalid="ignore"):
        inside = np.abs(inv_p - prior_p) <= np.float32(band) * np.abs(prior_p)
    return np.where(inside, inv_p, prior_p).astype(np.float32)


def far_guarded(inv_hw: np.ndarray, prior_inv_hw: np.ndarray, far_band: float) -> np.ndarray:
    """inv where its inverse depth is at least (1 - far_band) x the prior's, else the prior (float32,
    1/m): a refinement may move the estimate nearer or farther, but not to more than 1 / (1 -
    far_band) times the prior's depth. far_band in [0, 1)."""
    if not (np.isfinite(far_band) and 0.0 <= far_band < 1.0):
        raise ValueError(f"far_band must be in [0, 1), got {far_band}")
    inv = np.asarray(inv_hw, np.float32)
    prior = np.asarray(prior_inv_hw, np.float32)
    return np.where(inv < np.float32(1.0 - far_band) * prior, prior, inv).astype(np.float32, copy=False)


def hybrid_refine(ref_hw3: np.ndarray, meas_list_hw3: Sequence[np.ndarray], homs_list_d33: Sequence[np.ndarray],
                  inv_depths_d: np.ndarray, prior_inv_hw: np.ndarray, spread: float, window: int = 3,
                  p1_factor: float = 2.0, p2_factor: float = 32.0, paths: int = 8, band: float | None = None,
                  threads: int | None = None, sub_px: float | None = None) -> np.ndarray:
    """A prior inverse depth refined by the cost volume's own precision -> (H, W) float32, 1/m.

    The volume of the +-`window` planes around the prior's plane (`window_planes`,
    `cost_window.cost_volume_window`), semi-global aggregation over it (`window_sgm_aggregate`,
    P1 = p1_factor s, P2 = p2_factor s, s = `spread` in cost units), the minimum in each window
    (`select_in_window`: the prior kept where the window says nothing, or, with a `band`, where the
    minimum is more than band x the prior away from it). Images, homographies as
    `cost_volume.cost_volume_fast`, at the prior's size (H, W). sub_px: where neighbouring planes
    are further apart than that in the images (pixels), labels between the planes
    (`labels_per_plane`, `subdivided_planes`): +-window planes are then +-window x n labels."""
    prior = np.asarray(prior_inv_hw, np.float32)
    if prior.shape != tuple(ref_hw3.shape[:2]):
        raise ValueError(f"prior of shape {prior.shape} for images of {ref_hw3.shape[:2]}")
    if not np.isfinite(spread) or spread < 0:
        raise ValueError(f"spread must be finite and >= 0, got {spread}")
    if sub_px is not None and window > 0:
        n = labels_per_plane(prior, inv_depths_d, homs_list_d33, sub_px, window)
        if n > 1:
            inv_depths_d, homs_list_d33 = subdivided_planes(inv_depths_d, homs_list_d33, n)
            window *= n
    lo = window_planes(prior, inv_depths_d, window)
    k = min(2 * int(window) + 1, len(inv_depths_d))
    costs = cost_volume_window(ref_hw3, meas_list_hw3, homs_list_d33, lo, k, threads=threads)
    total = window_sgm_aggregate(costs, lo, p1_factor * spread, p2_factor * spread, paths=paths, threads=threads)
    return select_in_window(total, lo, inv_depths_d, prior, costs, band=band, threads=threads)


def hybrid_refine_coarse_to_fine(full: tuple[np.ndarray, Sequence[np.ndarray], Sequence[np.ndarray]],
                                 coarse: tuple[np.ndarray, Sequence[np.ndarray], Sequence[np.ndarray]],
                                 inv_depths_d: np.ndarray, prior_inv_hw: np.ndarray, spread: float,
                                 coarse_window: int, window: int, p1_factor: float = 2.0, p2_factor: float = 32.0,
                                 band: float | None = None, threads: int | None = None,
                                 sub_px: float | None = None) -> np.ndarray:
    """`hybrid_refine` twice, as tSGM does: first at the coarse images' size within +-coarse_window
    planes of the prior (area-downsampled), then at the full size within +-window planes of the prior
    plus the first stage's change to it, upsampled bilinearly (so that where the first stage kept
    its prior the second starts from the prior itself; with `sub_px`, over labels between the planes
    where they are further apart than that: `hybrid_refine`); with a `band`, the prior is kept where the
    result is more than band x it away.
    full / coarse: (reference, measurement images, homographies) as `hybrid_refine` takes them;
    prior at the full size (H, W) -> inverse depth (H, W) float32, 1/m."""
    prior = np.asarray(prior_inv_hw, np.float32)
    h, w = prior.shape
    ch, cw = coarse[0].shape[:2]
    coarse_prior = cv2.resize(prior, (cw, ch), interpolation=cv2.INTER_AREA)
    first = hybrid_refine(*coarse, inv_depths_d, coarse_prior, spread, coarse_window, p1_factor, p2_factor,
                          threads=threads)
    start = prior + cv2.resize(first - coarse_prior, (w, h), interpolation=cv2.INTER_LINEAR)
    second = hybrid_refine(*full, inv_depths_d, start, spread, window, p1_factor, p2_factor, threads=threads,
                           sub_px=sub_px)
    return _banded(second.reshape(-1), prior.reshape(-1), band).reshape(h, w)

