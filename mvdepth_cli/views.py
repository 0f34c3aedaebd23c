"""One preparation of posed views for the plane-sweep cost volume, shared by inference
(`Predictor`) and training (`training.data`), so that a model is trained on the volumes it is run on.

Images are resized (area) to the network size, their K scaled per axis, normalised as the model's
settings say (channel order, mean, std), and each measurement frame gets its plane homographies
(reference pixel -> measurement pixel) in the settings' sampling convention.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from .checkpoint import ModelSettings
from .contrast import CONTRAST_SIGMA_PX, local_contrast
from .cost_volume import authors_sampling, normalize_image
from .geometry import inverse_depth_planes, plane_homographies, relative_pose, scale_intrinsics


def prepare_views(settings: ModelSettings, rgbs: Sequence[np.ndarray], Ks: Sequence[np.ndarray],
                  world_T_cams: Sequence[np.ndarray], size: tuple[int, int] | None = None,
                  sampling: str | None = None, inv_depths: np.ndarray | None = None
                  ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """-> (normalised float32 H x W x 3 images, reference first; one (D, 3, 3) homography stack per
    measurement image).

    rgbs: RGB uint8 images (any sizes); Ks: 3x3 for each as given; world_T_cams: 4x4 camera-to-world
    (m), reference first. size: (W, H) to work at (None: the settings' network size); sampling:
    "pixel" | "authors" (None: the settings'); inv_depths: the planes (None: the settings' D planes
    over their depth range)."""
    w, h = size or (settings.net_width_px, settings.net_height_px)
    sampling = settings.sampling if sampling is None else sampling
    if inv_depths is None:
        inv_depths = inverse_depth_planes(settings.n_planes, settings.min_depth, settings.max_depth)
    bgr = settings.color_order == "bgr"
    imgs, Ks_net = [], []
    for img, K in zip(rgbs, Ks):
        ih, iw = img.shape[:2]
        small = img if (iw, ih) == (w, h) else cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        imgs.append(normalize_image(small, bgr=bgr, mean=settings.mean, std=settings.std))
        Ks_net.append(scale_intrinsics(np.asarray(K, np.float64), w / iw, h / ih))
    homs = [plane_homographies(Ks_net[0], K_m, relative_pose(world_T_cams[0], T_m), inv_depths)
            for K_m, T_m in zip(Ks_net[1:], world_T_cams[1:])]
    if sampling == "authors":
        homs = [authors_sampling(H, w, h) for H in homs]
    return imgs, homs


def network_cost_images(settings: ModelSettings, imgs_hw3: list[np.ndarray]) -> list[np.ndarray]:
    """The images (normalised, reference first, at the network size) whose absolute differences make
    the network's cost volume: as they are, or for `cost_images` "contrast" their local contrast
    (`contrast.local_contrast`, its sigma scaled from 320 px wide to the images' width)."""
    if settings.cost_images == "raw":
        return imgs_hw3
    sigma_px = CONTRAST_SIGMA_PX * imgs_hw3[0].shape[1] / 320.0
    return [local_contrast(img, sigma_px) for img in imgs_hw3]
