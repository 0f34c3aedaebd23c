"""Coloured point clouds from depth maps: one frame's points (camera frame) and in world coordinates.

Points are float32 metres; colours uint8 RGB. Files are written by `depth_io.write_ply` and, for a
whole sequence streamed to disk, `depth_io.PlyStream` (re-exported here): one PLY layout.
"""
from __future__ import annotations

import numpy as np

from .depth_io import PlyStream

__all__ = ["POINTS_SUFFIX", "POINT_STRIDE", "WORLD_POINT_STRIDE", "PlyStream", "frame_points", "world_points"]

POINTS_SUFFIX = ".points.ply"  # a frame S's cloud is S.points.ply
POINT_STRIDE = 4  # every 4th pixel along both axes: a frame gives at most H*W/16 points


def frame_points(inv_depth_hw: np.ndarray, rgb_hw3: np.ndarray, K: np.ndarray,
                 stride: int = POINT_STRIDE) -> tuple[np.ndarray, np.ndarray]:
    """Back-project every `stride`-th pixel (rows and columns, from pixel 0) with a valid inverse depth.

    inv_depth_hw: (H, W) 1/m; rgb_hw3: (H, W, 3) uint8 of the same size; K: 3x3 of that size.
    Returns camera-frame points (N, 3) float32 (m, z along the optical axis) and colours (N, 3) uint8.
    """
    inv = np.asarray(inv_depth_hw, dtype=np.float32)
    if rgb_hw3.shape[:2] != inv.shape:
        raise ValueError(f"image {rgb_hw3.shape[:2]} and inverse depth {inv.shape} differ in size")
    v, u = np.mgrid[0:inv.shape[0]:stride, 0:inv.shape[1]:stride]
    inv_s = inv[v, u]
    ok = np.isfinite(inv_s) & (inv_s > 0)
    uv1_n3 = np.stack([u[ok], v[ok], np.ones(int(ok.sum()))], axis=1).astype(np.float64)
    rays_n3 = uv1_n3 @ np.linalg.inv(np.asarray(K, np.float64)).T
    points_n3 = rays_n3 / inv_s[ok].astype(np.float64)[:, None]
    return points_n3.astype(np.float32), np.ascontiguousarray(rgb_hw3[v[ok], u[ok]], dtype=np.uint8)


WORLD_POINT_STRIDE = 8  # sparser for the whole sequence: neighbouring frames see the same surfaces


def world_points(inv_depth_hw: np.ndarray, rgb_hw3: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray,
                 stride: int = WORLD_POINT_STRIDE) -> tuple[np.ndarray, np.ndarray]:
    """`frame_points` moved to world coordinates by the 4x4 camera-to-world pose -> (N, 3) float32 m, (N, 3) uint8."""
    points_n3, colors_n3 = frame_points(inv_depth_hw, rgb_hw3, K, stride)
    T = np.asarray(world_T_cam, np.float64)
    return (points_n3.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32), colors_n3
