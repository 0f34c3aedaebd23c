"""Pixels of the reference that no measurement frame sees, and filling them from the background.

A cost volume says nothing where the reference pixel is outside every measurement image or hidden
there behind something nearer: its cost compares unrelated pixels, and matching, learned or
semi-global, fattens the foreground into it. Given an inverse-depth estimate, `unseen` finds such
pixels by a z-buffer test in each measurement frame; `fill_from_background` gives each the
inverse depth of the farther surface next to it (the hidden surface is the one behind), as stereo
post-processing does (Hirschmüller 2008: occlusions filled from the second-lowest disparity of the
neighbours along 8 paths). Pure geometry and array work on plane homographies
(`geometry.plane_homographies`: reference pixel -> measurement pixel); nothing here knows of
files, networks or cameras' poses.
"""
from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache, partial

import numpy as np

from . import native

DIRECTIONS = 8  # the paths along which `fill_from_background` looks for seen pixels


def project_at_inverse_depth(inv_hw: np.ndarray, inv_depths_d: np.ndarray,
                             homs_d33: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each reference pixel lands in one measurement frame at its own inverse depth (1/m) ->
    (u, v) measurement pixels and z (m, its depth in that camera), float64 (H, W) each.

    Fronto-parallel planes' homographies K_m (R + t n^T rho) K_r^-1 are affine in the inverse depth
    rho, so any rho's is the line through the first and last planes'; the third coordinate of H p
    is z_m rho (the 3D point in the measurement camera is (R K_r^-1 p + t rho) / rho)."""
    inv = np.asarray(inv_hw, np.float64)
    planes = np.asarray(inv_depths_d, np.float64)
    homs = np.asarray(homs_d33, np.float64)
    if inv.ndim != 2 or homs.shape != (len(planes), 3, 3) or len(planes) < 2 or planes[-1] == planes[0]:
        raise ValueError(f"need an (H, W) inverse depth and (D >= 2, 3, 3) homographies of distinct planes, got "
                         f"{inv.shape} and {homs.shape} for {len(planes)} planes")
    h, w = inv.shape
    first, last = homs[0], homs[-1]
    t_hw = (inv - planes[0]) / (planes[-1] - planes[0])
    xs = np.arange(w, dtype=np.float64)[None, :]
    ys = np.arange(h, dtype=np.float64)[:, None]
    q = [first[r, 0] * xs + first[r, 1] * ys + first[r, 2]
         + t_hw * ((last[r, 0] - first[r, 0]) * xs + (last[r, 1] - first[r, 1]) * ys + (last[r, 2] - first[r, 2]))
         for r in range(3)]
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[0] / q[2], q[1] / q[2], q[2] / inv


def unseen(inv_hw: np.ndarray, inv_depths_d: np.ndarray, homs_list_d33: Sequence[np.ndarray],
           meas_sizes_hw: Sequence[tuple[int, int]], tol: float = 0.05, threads: int | None = None) -> np.ndarray:
    """The reference pixels (bool (H, W)) that no measurement frame sees at the estimated inverse
    depth (1/m): in each frame, outside its image (`meas_sizes_hw`: (H, W) each), behind the camera,
    or more than `tol` x the depth behind the nearest surface the estimate puts at the same
    measurement pixel (a z-buffer of every reference pixel's depth in that camera, each splatted
    onto the 2 x 2 pixels around where it lands, so that a surface seen at an angle leaves no holes).
    Non-finite or non-positive inverse depths count as unseen. threads: the compiled kernel's,
    one frame each (None: the cores)."""
    if not (np.isfinite(tol) and tol >= 0):
        raise ValueError(f"tolerance must be finite and >= 0, got {tol}")
    if len(homs_list_d33) == 0 or len(homs_list_d33) != len(meas_sizes_hw):
        raise ValueError("need one homography stack and one image size per measurement frame, and at least one")
    inv = np.asarray(inv_hw, np.float32)
    planes = np.asarray(inv_depths_d, np.float64)
    stacks = [np.asarray(homs, np.float64) for homs in homs_list_d33]
    if inv.ndim != 2 or len(planes) < 2 or planes[-1] == planes[0] or \
            any(homs.shape != (len(planes), 3, 3) for homs in stacks):
        raise ValueError(f"need an (H, W) inverse depth and (D >= 2, 3, 3) homographies of distinct planes, got "
                         f"{inv.shape} and {[homs.shape for homs in stacks]} for {len(planes)} planes")
    kernel = native.kernel("unseen_frame")
    if kernel is not None:
        inv = np.ascontiguousarray(inv)
        seen = [np.zeros(inv.shape, np.uint8) for _ in stacks]
        calls = [partial(kernel, inv, np.ascontiguousarray(homs[0]), np.ascontiguousarray(homs[-1]), float(planes[0]),
                         float(planes[-1]), *inv.shape, int(hm), int(wm), float(tol), out)
                 for homs, (hm, wm), out in zip(stacks, meas_sizes_hw, seen)]
        if native.workers(threads) > 1:
            native.run_parallel(calls)
        else:
            for call in calls:
                call()
        return ~np.logical_or.reduce(seen)
    inv64 = inv.astype(np.float64)
    unseen_hw = np.ones(inv.shape, bool)
    for homs, (hm, wm) in zip(stacks, meas_sizes_hw):
        u, v, z = project_at_inverse_depth(inv64, planes, homs)
        with np.errstate(invalid="ignore"):
            inside = (inv64 > 0) & (z > 0) & (u > -0.5) & (u < wm - 0.5) & (v > -0.5) & (v < hm - 0.5)
        ui, vi, zi = u[inside], v[inside], z[inside]
        x0 = np.floor(ui).astype(np.intp)
        y0 = np.floor(vi).astype(np.intp)
        zbuf = np.full(hm * wm, np.inf)
        for dy in (0, 1):
            yy = np.clip(y0 + dy, 0, hm - 1) * wm
            for dx in (0, 1):
                np.minimum.at(zbuf, yy + np.clip(x0 + dx, 0, wm - 1), zi)
        nearest = np.clip(np.rint(vi).astype(np.intp), 0, hm - 1) * wm + np.clip(np.rint(ui).astype(np.intp), 0, wm - 1)
        seen = np.zeros(inv.shape, bool)
        seen[inside] = zi <= zbuf[nearest] * (1.0 + tol)
        unseen_hw &= ~seen
    return unseen_hw


def inconsistent(inv_hw: np.ndarray, meas_inv_hw: np.ndarray, inv_depths_d: np.ndarray, homs_d33: np.ndarray,
                 meas_homs_d33: np.ndarray, max_px: float = 1.0) -> np.ndarray:
    """The left-right check of one reference and one measurement view, each with its own estimate ->
    bool (H, W): the reference pixels that land outside the measurement image at their inverse depth
    (1/m), or whose measurement pixel (nearest), taken back at the measurement view's own inverse
    depth there, misses them by more than max_px pixels. homs_d33: reference pixel -> measurement
    pixel; meas_homs_d33: measurement pixel -> reference pixel (the views swapped), both over
    inv_depths_d (the measurement view's inverse depths in its own camera)."""
    if not (np.isfinite(max_px) and max_px >= 0):
        raise ValueError(f"the left-right tolerance must be finite and >= 0 pixels, got {max_px}")
    inv = np.asarray(inv_hw, np.float32)
    meas_inv = np.asarray(meas_inv_hw, np.float32)
    if inv.ndim != 2 or meas_inv.ndim != 2:
        raise ValueError(f"need (H, W) inverse depths, got {inv.shape} and {meas_inv.shape}")
    hm, wm = meas_inv.shape
    u, v, _ = project_at_inverse_depth(inv, inv_depths_d, homs_d33)
    back_u, back_v, _ = project_at_inverse_depth(meas_inv, inv_depths_d, meas_homs_d33)
    with np.errstate(invalid="ignore"):
        inside = (inv > 0) & (u > -0.5) & (u < wm - 0.5) & (v > -0.5) & (v < hm - 0.5)
    nearest = np.clip(np.rint(np.where(inside, v, 0)), 0, hm - 1).astype(np.intp) * wm + \
        np.clip(np.rint(np.where(inside, u, 0)), 0, wm - 1).astype(np.intp)
    h, w = inv.shape
    miss = np.hypot(back_u.reshape(-1)[nearest] - np.arange(w)[None, :], back_v.reshape(-1)[nearest] - np.arange(h)[:, None])
    with np.errstate(invalid="ignore"):
        return ~(inside & (miss <= max_px))


@lru_cache(maxsize=8)
def _lines(h: int, w: int) -> tuple[np.ndarray, ...]:
    """Flat pixel indices of an h x w image along rows, columns, diagonals and anti-diagonals, one
    (lines, length) int array each, padded with -1: the four axes of `DIRECTIONS` paths."""
    grid = np.arange(h * w).reshape(h, w)

    def diagonals(g: np.ndarray) -> np.ndarray:
        n = min(h, w)
        out = np.full((h + w - 1, n), -1, np.intp)
        for i, k in enumerate(range(-(h - 1), w)):
            d = np.diagonal(g, offset=k)
            out[i, :len(d)] = d
        return out

    return grid, np.ascontiguousarray(grid.T), diagonals(grid), diagonals(grid[:, ::-1])


def _nearest_before(lines: np.ndarray, good_p: np.ndarray) -> np.ndarray:
    """Per line position, the flat index of the nearest good pixel before it on its line (itself
    included; -1: none)."""
    good = np.zeros(lines.shape, bool)
    real = lines >= 0
    good[real] = good_p[lines[real]]
    pos = np.where(good, np.arange(lines.shape[1])[None, :], -1)
    np.maximum.accumulate(pos, axis=1, out=pos)
    return np.where(pos >= 0, np.take_along_axis(lines, np.maximum(pos, 0), 1), -1)


def fill_from_background(inv_hw: np.ndarray, mask_hw: np.ndarray, rank: int = 1) -> np.ndarray:
    """The inverse depth (H, W) float32 (1/m) with every masked pixel replaced by the `rank`-th lowest
    (0: the lowest, the farthest surface) of the inverse depths of the nearest unmasked pixels along
    the `DIRECTIONS` paths through it (rows, columns, diagonals, both ways), the lowest where fewer
    than rank + 1 paths reach one; unchanged where none does. rank 1 (the second lowest) is robust
    to one path that crosses a wrong far value."""
    inv = np.asarray(inv_hw, np.float32)
    mask = np.asarray(mask_hw, bool)
    if inv.ndim != 2 or mask.shape != inv.shape:
        raise ValueError(f"need an (H, W) inverse depth and a mask of its shape, got {inv.shape} and {mask.shape}")
    if not 0 <= int(rank) < DIRECTIONS or int(rank) != rank:
        raise ValueError(f"rank must be an integer in 0..{DIRECTIONS - 1}, got {rank}")
    out = inv.copy()
    if not mask.any() or mask.all():
        return out
    h, w = inv.shape
    kernel = native.kernel("fill_background")
    if kernel is not None:
        kernel(np.ascontiguousarray(inv), np.ascontiguousarray(mask, np.uint8), out, h, w, int(rank))
        return out
    flat = inv.reshape(-1)
    good_p = ~mask.reshape(-1)
    holes = np.flatnonzero(mask)
    found = np.full((DIRECTIONS, len(holes)), np.inf, np.float32)
    slot = 0
    for lines in _lines(h, w):
        at = np.full(h * w, -1, np.intp)  # line position -> pixel: where each pixel sits in `lines`
        for way in (lines, lines[:, ::-1]):
            nearest = _nearest_before(way, good_p)
            real = way >= 0
            at[way[real]] = nearest[real]
            idx = at[holes]
            found[slot] = np.where(idx >= 0, flat[np.maximum(idx, 0)], np.inf)
            slot += 1
    found.sort(axis=0)
    count = np.isfinite(found).sum(0)
    pick = np.where(count > rank, found[int(rank)], found[0])
    reached = np.isfinite(pick)
    out.reshape(-1)[holes[reached]] = pick[reached]
    return out


def fill_unseen(inv_hw: np.ndarray, inv_depths_d: np.ndarray, homs_list_d33: Sequence[np.ndarray],
                meas_sizes_hw: Sequence[tuple[int, int]], tol: float = 0.05, rank: int = 1,
                threads: int | None = None) -> np.ndarray:
    """`fill_from_background` over the pixels `unseen` finds -> inverse depth (H, W) float32, 1/m."""
    mask = unseen(inv_hw, inv_depths_d, homs_list_d33, meas_sizes_hw, tol, threads)
    return fill_from_background(inv_hw, mask, rank)
