"""The accuracy protocol of the evaluation data (shared/data/README.md) as a library function.

Colour resized to 320x256 (area) with K scaled per axis; ground truth nearest-resized; valid
0.1 m < d < 50 m; reference frames every 5th frame from the first that has a measurement frame;
measurement frames by distance >= 0.10 m and axis change <= 30 deg; metrics per frame, averaged.
"""
from __future__ import annotations

from collections.abc import Callable
from collections.abc import Sequence as Sequence_
from dataclasses import dataclass, field

import cv2
import numpy as np
from tqdm import tqdm

from .datasets.base import Sequence
from .depth_io import resize_nearest
from .metrics import cp_off_edges, depth_metrics, mean_metrics
from .predictor import Predictor
from .selection import protocol_measurement_frames


@dataclass
class View:
    """One scored reference view: RGB uint8 images, K per image (reference first) at each image's own
    size, camera-to-world poses (m), ground-truth depth_m (H, W) of the reference (0 / non-finite =
    unknown) at any resolution."""

    name: str
    ref_rgb: np.ndarray
    meas_rgbs: list[np.ndarray]
    Ks: list[np.ndarray]
    world_T_ref: np.ndarray
    world_T_meas: list[np.ndarray]
    depth_m: np.ndarray


@dataclass
class ProtocolResult:
    summary: dict[str, float]
    frames: list[dict] = field(default_factory=list)
    seconds_per_frame: float = 0.0


def net_resolution_inverse_depth(predictor: Predictor, seq: Sequence, ref: int, meas: list[int],
                                 images: Callable[[int], np.ndarray]) -> np.ndarray:
    """Inverse depth (1/m) at the method's own resolution (`Predictor.estimate`) for one reference frame."""
    f = seq.frames
    return predictor.estimate(images(ref), [images(m) for m in meas], [f[i].K for i in [ref, *meas]],
                              f[ref].world_T_cam, [f[m].world_T_cam for m in meas])[0]


def score_frame(inv_depth: np.ndarray, gt_depth: np.ndarray, eval_size: tuple[int, int] = (320, 256),
                min_depth: float = 0.1, max_depth: float = 50.0) -> dict[str, float]:
    """The protocol's metrics of one prediction: inverse depth (1/m) at any size, resized bilinearly to
    `eval_size` (W, H); ground truth nearest-resized to it; plus `cp_off_edges` (C.P. more than 3 px
    from a ground-truth depth edge, `metrics.depth_edge_mask`)."""
    w, h = eval_size
    gt = resize_nearest(np.asarray(gt_depth, np.float32), h, w)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth)
    if inv_depth.shape != (h, w):
        inv_depth = cv2.resize(inv_depth, (w, h), interpolation=cv2.INTER_LINEAR)
    pred = np.where(inv_depth > 0, 1.0 / np.maximum(inv_depth, 1e-12), 0.0).astype(np.float32)
    m = depth_metrics(pred, gt, valid=valid, min_depth=min_depth, max_depth=max_depth)
    m["cp_off_edges"] = cp_off_edges(pred, gt, valid, min_depth, max_depth)
    return m


def evaluate_views(predictor: Predictor, views: Sequence_[View], progress: bool = True, desc: str = "views",
                   eval_size: tuple[int, int] = (320, 256)) -> ProtocolResult:
    """The protocol's metrics over independent views (stereo pairs, generated scenes): each view's
    inverse depth at the predictor's resolution (`Predictor.estimate`), scored by
    `score_frame`, averaged over views."""
    import time

    rows, t_total = [], 0.0
    for v in tqdm(views, desc=desc, disable=not progress, unit="view"):
        t0 = time.perf_counter()
        inv = predictor.estimate(v.ref_rgb, v.meas_rgbs, v.Ks, v.world_T_ref, v.world_T_meas)[0]
        t_total += time.perf_counter() - t0
        rows.append({"frame": v.name, **score_frame(inv, v.depth_m, eval_size)})
    return ProtocolResult(mean_metrics(rows), rows, t_total / max(len(rows), 1))


def evaluate_protocol(predictor: Predictor | None, seq: Sequence, every: int = 5, min_distance_m: float = 0.10,
                      max_angle_deg: float = 30.0, min_depth: float = 0.1, max_depth: float = 50.0,
                      constant: str | None = None, progress: bool = True,
                      eval_size: tuple[int, int] = (320, 256)) -> ProtocolResult:
    """Run the protocol with `predictor` (or, with constant="gt-median", the per-frame median-depth oracle).

    Metrics are taken at `eval_size` (320x256, the protocol's); a network that runs at another size
    has its inverse depth resized bilinearly to it (as `Predictor.predict` does for any output size).
    """
    import time

    pairs = protocol_measurement_frames(seq.poses, every, min_distance_m, max_angle_deg)
    cache: dict[int, np.ndarray] = {}

    def images(i: int) -> np.ndarray:
        if i not in cache:
            cache[i] = seq.load_image(i)
            if len(cache) > 16:
                cache.pop(next(iter(cache)))
        return cache[i]

    rows, t_total = [], 0.0
    w, h = eval_size
    for ref, meas in tqdm(pairs, desc=seq.name, disable=not progress, unit="frame"):
        gt_full = seq.load_depth(ref)
        t0 = time.perf_counter()
        if constant == "gt-median":
            gt = resize_nearest(gt_full, h, w)
            valid = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth)
            inv = np.full((h, w), 1.0 / float(np.median(gt[valid])) if valid.any() else 1.0, np.float32)
        else:
            inv = net_resolution_inverse_depth(predictor, seq, ref, meas, images)
        t_total += time.perf_counter() - t0
        m = score_frame(inv, gt_full, eval_size, min_depth, max_depth)
        rows.append({"frame": seq.frames[ref].name, "measurements": [seq.frames[i].name for i in meas], **m})
    return ProtocolResult(mean_metrics(rows), rows, t_total / max(len(rows), 1))
