"""Depth-accuracy metrics: the paper's four (Eq. 7-9) and the usual ones of later work.

Per frame, with d the predicted and g the ground-truth depth in metres:

- valid ground truth: finite g with min_depth < g < max_depth (0.1 m and 50 m by default), or the
  caller's `valid` mask (always intersected with finite g > 0);
- valid prediction: finite d > 0. A valid ground-truth pixel without a valid prediction is not
  scored by the error metrics; it only lowers `density`;
- over the n pixels where both are valid (`n_pixels`):
  `l1_rel` = mean |d - g| / g; `l1_inv` = mean |1/d - 1/g| (1/m);
  `sc_inv` = sqrt(mean(z^2) - mean(z)^2), z = log d - log g (zero for a pure scale error);
  `cp` = **percent** (0-100) of pixels with |d - g| / g < 0.10 (strict, as the paper's C.P.);
  `abs_rel` = mean |d - g| / g (the same quantity as `l1_rel`, under its later name);
  `sq_rel` = mean (d - g)^2 / g (m); `rmse` = sqrt(mean (d - g)^2) (m);
  `rmse_log` = sqrt(mean (log d - log g)^2);
  `delta1..3` = **fraction** (0-1) of pixels with max(d/g, g/d) < 1.25, 1.25^2, 1.25^3;
- `density` = **fraction** (0-1) of valid ground-truth pixels that have a valid prediction.

A frame with no valid ground truth has NaN metrics and density; one whose predictions are all
invalid has density 0 and NaN error metrics. `mean_metrics` averages each metric over the frames
where it is defined (mean of per-frame values, not of pixels), as the paper's tables do.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from . import native

MIN_DEPTH_M = 0.1
MAX_DEPTH_M = 50.0
CP_THRESHOLD = 0.10
DELTA = 1.25  # delta_k: max(d/g, g/d) < 1.25^k
EDGE_JUMP = 0.05  # an inverse-depth step of over 5 % between 4-neighbours is a depth edge
EDGE_RADIUS_PX = 3  # "away from depth edges" = more than 3 px from one

ERROR_KEYS = ("l1_rel", "l1_inv", "sc_inv", "cp", "abs_rel", "sq_rel", "rmse", "rmse_log",
              "delta1", "delta2", "delta3")
FRAME_KEYS = (*ERROR_KEYS, "density", "n_pixels")
SUMMARY_KEYS = (*ERROR_KEYS, "density", "n_frames", "n_pixels")
OPTIONAL_KEYS = ("cp_off_edges",)  # per-frame extras that `mean_metrics` averages where every frame has them


def valid_gt_mask(gt_depth: np.ndarray, min_depth: float = MIN_DEPTH_M,
                  max_depth: float = MAX_DEPTH_M) -> np.ndarray:
    """Bool mask of scored ground truth: finite and min_depth < g < max_depth (m)."""
    gt = np.asarray(gt_depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(gt) & (gt > min_depth) & (gt < max_depth)


def valid_pred_mask(pred_depth: np.ndarray) -> np.ndarray:
    """Bool mask of usable predictions: finite and > 0."""
    pred = np.asarray(pred_depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(pred) & (pred > 0)


def depth_metrics(pred_depth: np.ndarray, gt_depth: np.ndarray, valid: np.ndarray | None = None,
                  min_depth: float = MIN_DEPTH_M, max_depth: float = MAX_DEPTH_M) -> dict[str, float]:
    """Metrics of one frame (see the module docstring) from H x W depths in metres.

    Returns a dict with keys `FRAME_KEYS`; `n_pixels` is an int, the rest floats.
    Raises ValueError if the shapes differ.
    """
    pred = np.asarray(pred_depth, dtype=np.float64)
    gt = np.asarray(gt_depth, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction shape {pred.shape} differs from ground truth {gt.shape}")
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != gt.shape:
            raise ValueError(f"valid mask shape {valid.shape} differs from ground truth {gt.shape}")
    kernel = native.kernel("metric_sums")
    if valid is None and kernel is not None:  # one pass, same sums to float64 rounding
        rows = gt.shape[0] if gt.ndim == 2 else 1
        sums = kernel(np.ascontiguousarray(pred), np.ascontiguousarray(gt), rows,
                                   gt.size // max(rows, 1), float(min_depth), float(max_depth), CP_THRESHOLD, DELTA)
    else:
        sums = _metric_sums(pred, gt, valid, min_depth, max_depth)
    n_gt, n = int(sums[0]), int(sums[1])
    out: dict[str, float] = {k: float("nan") for k in ERROR_KEYS}
    out["density"] = n / n_gt if n_gt else float("nan")
    out["n_pixels"] = n
    if n == 0:
        return out
    s_rel, s_rel_d, s_z, s_z2, n_cp, s_rel_abs, s_abs2, *n_delta = sums[2:]
    mean_z2 = s_z2 / n
    out.update(
        l1_rel=s_rel / n,
        l1_inv=s_rel_d / n,
        sc_inv=float(np.sqrt(max(mean_z2 - (s_z / n) ** 2, 0.0))),
        cp=100.0 * n_cp / n,
        abs_rel=s_rel / n,
        sq_rel=s_rel_abs / n,
        rmse=float(np.sqrt(s_abs2 / n)),
        rmse_log=float(np.sqrt(mean_z2)),
        **{f"delta{k}": c / n for k, c in zip((1, 2, 3), n_delta)},
    )
    return out


def _metric_sums(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None, min_depth: float,
                 max_depth: float) -> tuple[float, ...]:
    """What `depth_metrics` needs, in numpy (the compiled `metric_sums` gives the same): n_gt, n,
    the sums of rel, rel / d, z, z^2, rel < CP, rel |d - g|, (d - g)^2 and the counts of
    max(d/g, g/d) below 1.25, 1.25^2, 1.25^3 over the n scored pixels (rel = |d - g| / g,
    z = log(d / g))."""
    if valid is None:
        gt_ok = valid_gt_mask(gt, min_depth, max_depth)
    else:
        with np.errstate(invalid="ignore"):
            gt_ok = valid & np.isfinite(gt) & (gt > 0)
    both = gt_ok & valid_pred_mask(pred)
    n_gt, n = int(gt_ok.sum()), int(both.sum())
    if n == 0:
        return (n_gt, 0) + (0.0,) * 10
    d, g = pred[both], gt[both]
    # |1/d - 1/g| = rel / d, (d - g)^2 / g = rel |d - g|. No np.dot: its BLAS threads would compete
    # with inference.
    abs_err = np.abs(d - g)
    rel = abs_err / g
    z = np.log(d / g)
    ratio = np.maximum(d / g, g / d)
    return (n_gt, n, float(rel.sum()), float((rel / d).sum()), float(z.sum()), float((z * z).sum()),
            int(np.count_nonzero(rel < CP_THRESHOLD)), float((rel * abs_err).sum()),
            float((abs_err * abs_err).sum()),
            *(int(np.count_nonzero(ratio < DELTA**k)) for k in (1, 2, 3)))


def depth_edge_mask(gt_depth: np.ndarray, jump: float = EDGE_JUMP, radius: int = EDGE_RADIUS_PX) -> np.ndarray:
    """Bool (H, W): pixels within `radius` px (Euclidean) of a ground-truth depth edge, i.e. a pair of
    4-neighbours whose inverse depths differ by more than `jump` of the smaller one, or of which one
    has depth (finite, > 0) and the other none (holes in measured depth sit at occlusions and
    discontinuities). What is left out is where "away from depth edges" is scored."""
    gt = np.asarray(gt_depth, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(np.isfinite(gt) & (gt > 0), 1.0 / gt, np.nan)
    edge = np.zeros(gt.shape, bool)
    for a, b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                 ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
        ia, ib = inv[a], inv[b]
        with np.errstate(invalid="ignore"):
            step = (np.abs(ia - ib) > jump * np.minimum(ia, ib)) | (np.isnan(ia) != np.isnan(ib))
        edge[a] |= step
        edge[b] |= step
    if radius <= 0 or not edge.any():
        return edge
    import cv2  # noqa: PLC0415 - only this function needs it

    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(edge.astype(np.uint8), disc).astype(bool)


def cp_off_edges(pred_depth: np.ndarray, gt_depth: np.ndarray, valid: np.ndarray | None = None,
                 min_depth: float = MIN_DEPTH_M, max_depth: float = MAX_DEPTH_M) -> float:
    """C.P. (%) over the scored pixels more than `EDGE_RADIUS_PX` from a depth edge (`depth_edge_mask`)."""
    keep = valid_gt_mask(gt_depth, min_depth, max_depth) if valid is None else np.asarray(valid, bool)
    keep = keep & ~depth_edge_mask(gt_depth)
    return depth_metrics(pred_depth, gt_depth, keep, min_depth, max_depth)["cp"]


def mean_metrics(frames: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Average per-frame metric dicts: each metric over the frames where it is finite.

    `n_frames` counts frames with any valid ground truth (defined density); `n_pixels` is the sum.
    Metrics no frame defines are NaN. Optional keys every frame has (`OPTIONAL_KEYS`, e.g.
    `cp_off_edges`) are averaged the same way.
    """
    frames = list(frames)
    out: dict[str, float] = {}
    extra = [k for k in OPTIONAL_KEYS if frames and all(k in f for f in frames)]
    for key in (*ERROR_KEYS, "density", *extra):
        values = np.array([f[key] for f in frames], dtype=np.float64)
        values = values[np.isfinite(values)]
        out[key] = float(values.mean()) if values.size else float("nan")
    out["n_frames"] = int(sum(1 for f in frames if np.isfinite(f["density"])))
    out["n_pixels"] = int(sum(int(f["n_pixels"]) for f in frames))
    return out
