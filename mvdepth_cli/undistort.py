"""Lens distortion removed: images of a distorted camera resampled to a pinhole camera of the same size.

The pinhole camera keeps the distorted one's focal lengths and principal point (and so the image
size); pixels whose ray falls outside the distorted image are black (0). Two sources of the
distortion model: a COLMAP camera (any perspective model, through pycolmap's own projection, so no
model is re-implemented here) and OpenCV's k1 k2 p1 p2 [k3] or fisheye k1..k4 (Nerfstudio).

Pixels are (u, v) with integer coordinates at pixel centres, as in `geometry`; COLMAP (and
Nerfstudio) put the centre of the top-left pixel at (0.5, 0.5), so their principal points are
0.5 px larger than ours for the same camera (`COLMAP_PIXEL_OFFSET`).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import make_K

COLMAP_PIXEL_OFFSET = 0.5  # COLMAP / Nerfstudio pixel coordinates minus ours
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


@dataclass
class Undistortion:
    """A remap from a distorted image to the pinhole camera `K` of the same (W, H) `size`:
    map_x, map_y (H, W) float32 hold, for each pinhole pixel, where it lies in the distorted image."""

    K: np.ndarray
    size: tuple[int, int]
    map_x: np.ndarray
    map_y: np.ndarray
    model: str

    def apply(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """The image as the pinhole camera sees it: (H, W[, C]) -> same shape and dtype; bilinear,
        or `nearest` (depth maps: no value between a foreground and a background one)."""
        if image.shape[1::-1] != self.size:
            raise ValueError(f"image is {image.shape[1]}x{image.shape[0]}, the camera {self.size[0]}x{self.size[1]}")
        return cv2.remap(image, self.map_x, self.map_y, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _pixel_rays(K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H*W, 3) rays (z = 1) of the pinhole camera K's pixel centres, row by row."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)


def _maps(source_uv: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    w, h = size
    uv = np.where(np.isfinite(source_uv), source_uv, -1e6).astype(np.float32)  # no projection: outside
    return uv[:, 0].reshape(h, w).copy(), uv[:, 1].reshape(h, w).copy()


def colmap_pinhole_K(camera) -> np.ndarray:  # noqa: ANN001 - a pycolmap.Camera
    """3x3 K (our pixel convention) of a COLMAP camera's focal lengths and principal point."""
    f = [camera.params[i] for i in camera.focal_length_idxs()]
    cx, cy = (camera.params[i] - COLMAP_PIXEL_OFFSET for i in camera.principal_point_idxs())
    return make_K(f[0], f[-1], cx, cy)


def colmap_undistortion(camera) -> Undistortion:  # noqa: ANN001 - a pycolmap.Camera (perspective)
    """The remap of a COLMAP camera of any perspective model to its pinhole part, at its own size."""
    K = colmap_pinhole_K(camera)
    size = (int(camera.width), int(camera.height))
    source = np.asarray(camera.img_from_cam(_pixel_rays(K, size)), np.float64) - COLMAP_PIXEL_OFFSET
    return Undistortion(K, size, *_maps(source, size), camera.model.name)


def opencv_undistortion(K: np.ndarray, distortion: np.ndarray, size: tuple[int, int],
                        fisheye: bool = False) -> Undistortion:
    """The remap of a camera with OpenCV distortion (k1 k2 p1 p2 [k3]; `fisheye`: k1 k2 k3 k4) to the
    pinhole camera K (our pixel convention), at (W, H) `size`."""
    rays = _pixel_rays(K, size)[:, None, :]
    dist = np.asarray(distortion, np.float64).reshape(-1)
    if fisheye:
        source, _ = cv2.fisheye.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)
    else:
        source, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)
    return Undistortion(np.asarray(K, np.float64), size, *_maps(source.reshape(-1, 2), size),
                        "OPENCV_FISHEYE" if fisheye else "OPENCV")
