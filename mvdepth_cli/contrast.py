"""Local contrast normalisation of images for matching: each channel minus its Gaussian-weighted
local mean, divided by its local standard deviation (plus a floor). Matching costs over such images
ignore a gain and an offset that vary slowly over the image (exposure, vignetting, white balance)
and weigh faint texture as much as strong texture. Pure image arithmetic: nothing here knows of
cameras or networks.
"""
from __future__ import annotations

from functools import partial

import cv2
import numpy as np

from . import native

CONTRAST_SIGMA_PX = 3.0  # Gaussian sigma of the local statistics at 320x256 (MODEL_CARD.md, the hybrid's cost)
CONTRAST_FLOOR = 0.02  # added to the local standard deviation, in the units of the image given


def gaussian_taps(sigma_px: float) -> np.ndarray:
    """The float32 Gaussian cv2.GaussianBlur takes for float images at this sigma (px): 2 r + 1 taps,
    r = round(4 sigma), summing to 1."""
    return cv2.getGaussianKernel(int(round(sigma_px * 8 + 1)) | 1, sigma_px, cv2.CV_32F).reshape(-1)


def local_contrast(img_hw3: np.ndarray, sigma_px: float = CONTRAST_SIGMA_PX,
                   floor: float = CONTRAST_FLOOR, threads: int | None = 1) -> np.ndarray:
    """(I - G*I) / (sqrt(G*(I - G*I)^2) + floor) per channel, G a Gaussian of `sigma_px` pixels
    (borders mirrored) -> float32 of the input's shape, near-unit local standard deviation where
    the image has texture, 0 where it is flat. `floor` is in the input's intensity units. The
    compiled kernel (`native`; bands of rows on `threads` threads, None: the cores, the same numbers
    on any number) where it was built, else OpenCV: the same numbers to float32 rounding."""
    if not (np.isfinite(sigma_px) and sigma_px > 0):
        raise ValueError(f"sigma must be finite and > 0, got {sigma_px}")
    if not (np.isfinite(floor) and floor > 0):
        raise ValueError(f"floor must be finite and > 0, got {floor}")
    img = np.asarray(img_hw3, np.float32)
    if img.ndim not in (2, 3) or min(img.shape[:2]) < 1:
        raise ValueError(f"need an (H, W) or (H, W, C) image, got shape {img.shape}")
    shape = img.shape
    img = np.ascontiguousarray(img)
    kernel = native.kernel("local_contrast")
    if kernel is not None:
        g = gaussian_taps(sigma_px)
        out = np.empty_like(img)
        h, w, c = shape[0], shape[1], 1 if img.ndim == 2 else shape[2]
        native.run_parallel([partial(kernel, img, out, g, h, w, c, len(g) // 2, float(floor), y0, y1)
                             for y0, y1 in native.spans(h, native.workers(threads))])
        return out
    # in place where it can be: three fresh image-sized buffers per call cost more than the arithmetic
    centred = cv2.GaussianBlur(img, (0, 0), sigma_px)
    np.subtract(img, centred.reshape(shape), out=centred.reshape(shape))  # img - its local mean
    scale = cv2.GaussianBlur(np.square(centred), (0, 0), sigma_px)
    np.maximum(scale, 0.0, out=scale)
    np.sqrt(scale, out=scale)
    np.add(scale, np.float32(floor), out=scale)
    np.divide(centred, scale, out=centred)
    return centred.reshape(shape)
