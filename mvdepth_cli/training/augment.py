"""Augmentation of paper sec. 4.3.

- photometric: brightness, contrast, colour and noise on each image before the cost volume;
- depth range: ground-truth depth and camera translations scaled together by U(0.5, 1.5);
- geometric: random horizontal / vertical flips and a zoom in [1.0, 1.2] applied together to the
  cost volume, the reference image and the ground truth (cropped back to size);
- pose noise (ours, off by default): for a share of the samples, the measurement poses the cost
  volume is built with carry an error like a tracker's (the images stay those of the true poses).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class AugmentConfig:
    photometric: bool = True
    depth_range: bool = True
    flips: bool = True
    zoom: bool = True
    depth_scale_range: tuple[float, float] = (0.5, 1.5)
    zoom_range: tuple[float, float] = (1.0, 1.2)
    pose_noise: float = 0.0  # share of samples whose measurement poses are perturbed (`noisy_poses`)
    pose_noise_max: tuple[float, float] = (0.6, 0.015)  # (degrees, metres per axis): the largest sigmas


def photometric(rgb_hw3: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, per-channel colour gain and Gaussian noise on a uint8/float RGB image -> uint8."""
    img = rgb_hw3.astype(np.float32)
    mean = img.mean()
    contrast = rng.uniform(0.8, 1.2)
    brightness = rng.uniform(-20.0, 20.0)
    gain_3 = rng.uniform(0.9, 1.1, size=3).astype(np.float32)
    img = (img - mean) * contrast + mean + brightness
    img = img * gain_3
    img = img + rng.normal(0.0, rng.uniform(0.0, 4.0), size=img.shape).astype(np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def scale_depth_range(depth_m: np.ndarray, world_T_cams: list[np.ndarray], factor: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """Scale the world (depths and camera positions) by `factor`; the images stay valid views of it."""
    scaled = []
    for T in world_T_cams:
        T2 = T.copy()
        T2[:3, 3] *= factor
        scaled.append(T2)
    return depth_m * factor, scaled


def perturb_pose(world_T_cam: np.ndarray, rng: np.random.Generator, rot_sigma_deg: float,
                 trans_sigma_m: float) -> np.ndarray:
    """The camera-to-world pose with a random error: a rotation of Gaussian angles (one sigma
    `rot_sigma_deg` per axis) and a Gaussian translation (`trans_sigma_m` per axis), in the camera's frame."""
    delta = np.eye(4)
    delta[:3, :3] = cv2.Rodrigues(np.deg2rad(rng.normal(0.0, rot_sigma_deg, 3)))[0]
    delta[:3, 3] = rng.normal(0.0, trans_sigma_m, 3)
    return np.asarray(world_T_cam, np.float64) @ delta


def noisy_poses(world_T_meas: list[np.ndarray], rng: np.random.Generator,
                max_sigmas: tuple[float, float]) -> list[np.ndarray]:
    """The measurement poses, each perturbed (`perturb_pose`) with sigmas u x `max_sigmas` (degrees,
    metres), u ~ U(0, 1) once per sample: from a perfect tracker's to three times a good SLAM
    system's (0.2 degrees, 5 mm) at the default."""
    u = float(rng.uniform(0.0, 1.0))
    return [perturb_pose(T, rng, u * max_sigmas[0], u * max_sigmas[1]) for T in world_T_meas]


def flip(cost_dhw: torch.Tensor, ref_3hw: torch.Tensor, gt_1hw: torch.Tensor, horizontal: bool, vertical: bool):
    """Mirror the cost volume, the reference image and the ground truth together."""
    dims = ([2] if horizontal else []) + ([1] if vertical else [])
    if not dims:
        return cost_dhw, ref_3hw, gt_1hw
    return cost_dhw.flip(dims), ref_3hw.flip(dims), gt_1hw.flip(dims)


def zoom(cost_dhw: torch.Tensor, ref_3hw: torch.Tensor, gt_1hw: torch.Tensor, factor: float,
         offset_yx: tuple[float, float]):
    """Enlarge by `factor` (>= 1) and crop back to the input size at a relative offset in [0, 1]^2.

    A zoom is a change of focal length, which leaves each pixel's cost per plane unchanged, so it
    keeps the multi-view geometry. Ground truth is resized with nearest neighbour (no mixing of invalid pixels).
    """
    if factor <= 1.0 + 1e-6:
        return cost_dhw, ref_3hw, gt_1hw
    h, w = ref_3hw.shape[-2:]
    H, W = int(round(h * factor)), int(round(w * factor))
    y0 = int(round(offset_yx[0] * (H - h)))
    x0 = int(round(offset_yx[1] * (W - w)))

    def resize(x: torch.Tensor, mode: str) -> torch.Tensor:
        kw = {"align_corners": False} if mode == "bilinear" else {}
        return F.interpolate(x[None].float(), size=(H, W), mode=mode, **kw)[0][:, y0:y0 + h, x0:x0 + w]

    return (resize(cost_dhw, "bilinear").to(cost_dhw.dtype), resize(ref_3hw, "bilinear"),
            resize(gt_1hw, "nearest"))


def geometric(cost_dhw: torch.Tensor, ref_3hw: torch.Tensor, gt_1hw: torch.Tensor, rng: np.random.Generator,
              cfg: AugmentConfig):
    """Random flips and zoom (as configured) applied consistently."""
    if cfg.flips:
        cost_dhw, ref_3hw, gt_1hw = flip(cost_dhw, ref_3hw, gt_1hw, bool(rng.random() < 0.5), bool(rng.random() < 0.5))
    if cfg.zoom:
        factor = float(rng.uniform(*cfg.zoom_range))
        cost_dhw, ref_3hw, gt_1hw = zoom(cost_dhw, ref_3hw, gt_1hw, factor, (float(rng.random()), float(rng.random())))
    return cost_dhw, ref_3hw, gt_1hw
