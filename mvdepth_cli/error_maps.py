"""`eval`'s error-map figures: predicted and ground-truth inverse depth and their difference, each
colour-mapped with a colour bar (1/m)."""
from __future__ import annotations

import math

import cv2
import numpy as np

from . import depth_io


def _inverse(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    inv = np.full(depth.shape, np.nan, dtype=np.float64)
    inv[valid] = 1.0 / depth[valid]
    return inv


def _panel(values: np.ndarray, lo: float, hi: float, title: str, zoom: int) -> np.ndarray:
    """One figure panel: title band, colour-mapped values (zoomed), colour bar with its range."""
    image = depth_io.colorize(values, lo, hi)
    image = np.repeat(np.repeat(image, zoom, axis=0), zoom, axis=1)
    w = image.shape[1]
    font, scale, white = cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255)
    top = np.full((24, w, 3), 32, np.uint8)
    cv2.putText(top, title, (4, 17), font, scale, white, 1, cv2.LINE_AA)
    ramp = np.tile(np.linspace(lo, hi, w)[None, :], (12, 1))
    labels = np.full((20, w, 3), 32, np.uint8)
    cv2.putText(labels, f"{lo:.3g}", (2, 15), font, scale, white, 1, cv2.LINE_AA)
    text = f"{hi:.3g}"
    cv2.putText(labels, text, (w - 2 - cv2.getTextSize(text, font, scale, 1)[0][0], 15), font, scale,
                white, 1, cv2.LINE_AA)
    return np.vstack([top, image, np.full((4, w, 3), 32, np.uint8), depth_io.colorize(ramp, lo, hi), labels])


def error_map_figure(pred_depth: np.ndarray, gt_depth: np.ndarray, gt_valid: np.ndarray) -> np.ndarray:
    """uint8 RGB figure: predicted inverse depth | ground-truth inverse depth | |1/d - 1/g|, each with
    a colour bar (1/m); the first two share one range; pixels without a value are black."""
    pred_ok = np.isfinite(pred_depth) & (pred_depth > 0)
    pred_inv, gt_inv = _inverse(pred_depth, pred_ok), _inverse(gt_depth, gt_valid)
    error = np.abs(pred_inv - gt_inv)  # NaN unless both are valid
    lo, hi = depth_io.robust_range(gt_inv if gt_valid.any() else pred_inv, percentiles=(0.0, 100.0))
    _, err_hi = depth_io.robust_range(error, percentiles=(0.0, 99.0))
    zoom = max(1, math.ceil(240 / pred_depth.shape[1]))
    panels = [_panel(pred_inv, lo, hi, "prediction 1/d (1/m)", zoom),
              _panel(gt_inv, lo, hi, "ground truth 1/g (1/m)", zoom),
              _panel(error, 0.0, err_hi, "|1/d - 1/g| (1/m)", zoom)]
    gap = np.full((panels[0].shape[0], 6, 3), 32, np.uint8)
    return np.hstack([panels[0], gap, panels[1], gap, panels[2]])
