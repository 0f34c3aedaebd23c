"""Per-pixel confidence of an inverse-depth estimate, from the cost volume it came from and its own
smoothness: 1 where the images say clearly that the estimate is right, 0 where they say nothing or
disagree. Pure numpy / OpenCV; knows nothing of the network.

confidence = match x winner x smooth, each in [0, 1]:

- match: 1 - c(estimate) / median_d c(d), over the cost volume box-aggregated over 5x5 pixels, c
  interpolated at the estimate's (fractional) plane: how much better the estimate's depth matches
  the images than a typical depth (the median plane's cost) does (0 where the costs are flat: no texture, out of view);
- winner: exp(-|inv - inv_wta| / (2 plane steps)), inv_wta the aggregated volume's minimum: does the
  estimate agree with the depth the images alone prefer;
- smooth: exp(-std / (0.05 mean)) of the estimate's inverse depth over 7x7 pixels: estimates are
  least reliable at depth edges and in noisy patches.

Chosen on generated scenes only (seeds 50,000,000 on: `benchmarks/confidence.py`) among single terms
(match, winner, smooth, distinctiveness of the minimum, agreement of the hybrid's refined value with
the network's, texture) and their products; masking by it removes the largest errors first.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .errors import MvdepthError, file_error

AGG_BOX = 5  # px, at the cost volume's resolution
WINNER_PLANES = 2.0  # plane steps at which `winner` falls to 1/e
SMOOTH_BOX = 7  # px, at the estimate's resolution
SMOOTH_REL = 0.05  # relative std of inverse depth at which `smooth` falls to 1/e
CODE_MAX = 255  # S.confidence.png: uint8, confidence x 255 rounded


def _planes_last(cost_dhw: np.ndarray | Any) -> np.ndarray:
    """(H, W, D) float32 contiguous (the network's cost volume is already a view of such memory)."""
    if hasattr(cost_dhw, "detach"):  # a torch tensor (torch is not imported here: `mvdepth --help` stays light)
        cost_dhw = cost_dhw.detach().float().cpu().numpy()
    return np.ascontiguousarray(np.moveaxis(np.asarray(cost_dhw, np.float32), 0, -1))


def _resized(a_hw: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    a_hw = np.asarray(a_hw, np.float32)
    if a_hw.shape == shape:
        return a_hw
    return cv2.resize(a_hw, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def confidence_terms(cost_dhw: np.ndarray | Any, inv_depths_d: np.ndarray,
                     inv_hw: np.ndarray) -> dict[str, np.ndarray]:
    """The three terms (module docstring), float32 in [0, 1] at the estimate's resolution.

    cost_dhw: (D, h, w) cost volume (any layout; a torch tensor on any device too), plane d at
    inverse depth inv_depths_d[d] (1/m, evenly spaced); inv_hw: (H, W) inverse depth (1/m) of the
    estimate, any resolution of the volume's aspect ratio."""
    cost_hwd = _planes_last(cost_dhw)
    h, w, D = cost_hwd.shape
    agg_hwd = cv2.blur(cost_hwd, (AGG_BOX, AGG_BOX), borderType=cv2.BORDER_REFLECT)  # each plane (channel) alone
    inv = np.asarray(inv_hw, np.float32)
    inv_small = _resized(np.nan_to_num(inv, nan=0.0, posinf=0.0, neginf=0.0), (h, w))
    planes = np.asarray(inv_depths_d, np.float64)
    step = (planes[-1] - planes[0]) / (D - 1)
    p = np.clip((inv_small - planes[0]) / step, 0.0, D - 1.0)
    i0 = np.minimum(np.floor(p).astype(np.intp), D - 2)
    frac = (p - i0).astype(np.float32)
    c0 = np.take_along_axis(agg_hwd, i0[..., None], axis=-1)[..., 0]
    c1 = np.take_along_axis(agg_hwd, i0[..., None] + 1, axis=-1)[..., 0]
    c_est = c0 + frac * (c1 - c0)
    c_med = np.partition(agg_hwd, D // 2, axis=-1)[..., D // 2]  # the upper median (8x faster than np.median)
    match = np.clip(1.0 - c_est / np.maximum(c_med, 1e-6), 0.0, 1.0)
    inv_wta = planes[0] + step * np.argmin(agg_hwd, axis=-1)
    winner = np.exp(-np.abs(inv_small - inv_wta) / (WINNER_PLANES * step))
    mean = cv2.blur(inv, (SMOOTH_BOX, SMOOTH_BOX), borderType=cv2.BORDER_REFLECT)
    sq = cv2.blur(inv * inv, (SMOOTH_BOX, SMOOTH_BOX), borderType=cv2.BORDER_REFLECT)
    std = np.sqrt(np.maximum(sq - mean * mean, 0.0))
    smooth = np.exp(-std / (SMOOTH_REL * np.maximum(mean, 1e-3)))
    shape = inv.shape
    return {"match": _resized(match, shape), "winner": _resized(winner.astype(np.float32), shape),
            "smooth": smooth.astype(np.float32)}


def confidence_map(cost_dhw: np.ndarray | Any, inv_depths_d: np.ndarray, inv_hw: np.ndarray) -> np.ndarray:
    """(H, W) float32 confidence in [0, 1] of the estimate `inv_hw` (1/m) from its cost volume
    (`confidence_terms`: match x winner x smooth); 0 where the estimate is not a positive finite
    inverse depth."""
    terms = confidence_terms(cost_dhw, inv_depths_d, inv_hw)
    conf = terms["match"] * terms["winner"] * terms["smooth"]
    inv = np.asarray(inv_hw)
    conf[~(np.isfinite(inv) & (inv > 0))] = 0.0
    return np.clip(conf, 0.0, 1.0).astype(np.float32)


def confidence_codes(conf_hw: np.ndarray) -> np.ndarray:
    """Confidence in [0, 1] -> S.confidence.png's uint8 codes (x 255, rounded; NaN -> 0)."""
    c = np.nan_to_num(np.asarray(conf_hw, np.float32), nan=0.0)
    return np.rint(np.clip(c, 0.0, 1.0) * CODE_MAX).astype(np.uint8)


def confidence_from_codes(codes_hw: np.ndarray) -> np.ndarray:
    """S.confidence.png's codes -> confidence in [0, 1] (float32)."""
    return np.asarray(codes_hw, np.float32) / CODE_MAX


def check_min_confidence(min_confidence: float) -> None:
    """A one-line `MvdepthError` unless 0 <= min_confidence <= 1."""
    if not (isinstance(min_confidence, (int, float)) and 0.0 <= min_confidence <= 1.0):
        raise MvdepthError(f"--min-confidence {min_confidence} is out of range (0 to 1; 0 masks nothing)")


def confident(codes_hw: np.ndarray, min_confidence: float) -> np.ndarray:
    """(H, W) bool: the pixels whose confidence (as written, code / 255) is at least `min_confidence`;
    the one rule for the depth PNG and the point clouds, so that a frame read back masks as written."""
    if min_confidence <= 0:
        return np.ones(np.shape(codes_hw), bool)
    return np.asarray(codes_hw, np.float64) / CODE_MAX >= min_confidence


def masked_inverse_depth(inv_hw: np.ndarray, codes_hw: np.ndarray | None, min_confidence: float) -> np.ndarray:
    """`inv_hw` with 0 (invalid) where the confidence is below `min_confidence` (a copy; as is when
    nothing is masked or no confidence is given)."""
    if codes_hw is None or min_confidence <= 0:
        return inv_hw
    out = np.array(inv_hw, np.float32)
    out[~confident(codes_hw, min_confidence)] = 0.0
    return out


def write_confidence_png(path: str | Path, conf_hw: np.ndarray) -> np.ndarray:
    """Write S.confidence.png (uint8, one channel, confidence x 255 rounded; given uint8 codes, those)
    atomically -> its codes."""
    from .depth_io.images import write_png  # noqa: PLC0415

    codes = conf_hw if np.asarray(conf_hw).dtype == np.uint8 else confidence_codes(conf_hw)
    write_png(path, codes)
    return codes


def read_confidence_png(path: str | Path) -> np.ndarray:
    """S.confidence.png -> its uint8 codes (H, W) (`confidence_from_codes` gives [0, 1]); one-line
    errors for a file that is not an 8-bit single-channel PNG."""
    from .depth_io.images import decode_image  # noqa: PLC0415

    path = Path(path)
    image = decode_image(path)
    if image.dtype != np.uint8 or image.ndim != 2:
        kind = f"{image.dtype.itemsize * 8}-bit, {1 if image.ndim == 2 else image.shape[2]} channel(s)"
        raise file_error(path, f"a confidence PNG must be 8-bit single-channel, this one is {kind}")
    return image
